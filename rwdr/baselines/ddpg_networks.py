"""DDPG's actor and critic (Lillicrap et al., Sec. 7, low-dimensional case; the overview is
:mod:`rwdr.baselines.ddpg`'s docstring)."""

from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.data import Bounded

# Lillicrap et al. (2016), Sec. 7: final layers of actor and critic U[-3e-3, 3e-3], "to ensure the
# initial outputs for the policy and value estimates were near zero". Not in BaselineConf.
FINAL_LAYER_INIT = 3e-3


def fan_in_uniform_(layer: nn.Linear, bound: float | None = None) -> nn.Linear:
    """Weights and bias U[-bound, bound]; bound = 1/sqrt(fan-in) unless given."""
    bound = 1 / math.sqrt(layer.in_features) if bound is None else bound
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.uniform_(layer.bias, -bound, bound)
    return layer


class ActionBox(nn.Module):
    """The affine map between the action box ``center +- scale`` and [-1, 1]."""

    def __init__(self, spec: Bounded):
        super().__init__()
        low, high = spec.space.low.float(), spec.space.high.float()
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("scale", (high - low) / 2)

    def to_box(self, unit: torch.Tensor) -> torch.Tensor:
        return self.center + self.scale * unit

    def to_unit(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.center) / self.scale


class ActorNet(nn.Module):
    """``mu(s)``: Linear-ReLU per hidden width, then Linear and tanh scaled to the action box."""

    def __init__(self, n_features: int, hidden: list[int], spec: Bounded):
        super().__init__()
        widths = [n_features, *hidden]
        layers: list[nn.Module] = []
        for fan_in, width in zip(widths[:-1], widths[1:], strict=True):
            layers += [fan_in_uniform_(nn.Linear(fan_in, width)), nn.ReLU()]
        n_actions = spec.shape[-1]
        layers.append(fan_in_uniform_(nn.Linear(widths[-1], n_actions), FINAL_LAYER_INIT))
        self.body = nn.Sequential(*layers)
        self.box = ActionBox(spec)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.box.to_box(torch.tanh(self.body(observation)))


class CriticNet(nn.Module):
    """``Q(s, a)``: the state alone through the first layer, the (normalised) action joins at the
    second one (Lillicrap et al., Sec. 7), ReLU after each hidden layer, linear output."""

    def __init__(self, n_features: int, hidden: list[int], spec: Bounded):
        super().__init__()
        n_actions = spec.shape[-1]
        self.state_layer = fan_in_uniform_(nn.Linear(n_features, hidden[0]))
        widths = [hidden[0] + n_actions, *hidden[1:]]
        self.layers = nn.ModuleList(
            fan_in_uniform_(nn.Linear(fan_in, width))
            for fan_in, width in zip(widths[:-1], widths[1:], strict=True)
        )
        self.output = fan_in_uniform_(nn.Linear(widths[-1], 1), FINAL_LAYER_INIT)
        self.box = ActionBox(spec)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.state_layer(observation))
        h = torch.cat([h, self.box.to_unit(action)], -1)
        for layer in self.layers:
            h = torch.relu(layer(h))
        return self.output(h)


# -- the networks of one trial -------------------------------------------------------------------
def make_networks(
    baseline: DictConfig, n_features: int, action_spec: Bounded, device: torch.device
) -> tuple[ActorNet, CriticNet]:
    """A trial's actor and critic from ``cfg.baseline``, drawn from the global generator in
    that order. ``action_spec`` is the env's unbatched action spec (a ``Bounded`` box)."""
    hidden = list(baseline.hidden)
    spec = action_spec.to(device)
    return (
        ActorNet(n_features, hidden, spec).to(device),
        CriticNet(n_features, hidden, spec).to(device),
    )
