# DDPG on the raw features (docs/method.md, "Baselines"): python -m rwdr.train baseline=ddpg. Lillicrap et al.,
# "Continuous control with deep reinforcement learning", ICLR 2016, Sec. 7 "Experiment details".
defaults:
  - base_baseline
  - _self_

name: ddpg
actor_lr: 1.0e-4            # Adam, actor (Lillicrap et al.)
critic_lr: 1.0e-3           # Adam, critic (Lillicrap et al.)
critic_weight_decay: 1.0e-2 # L2 weight decay on the critic only (Lillicrap et al.)
gamma: 0.99                 # discount (Lillicrap et al.)
tau: 0.001                  # soft target updates of actor and critic (Lillicrap et al.)
batch_size: 64              # minibatch, low-dimensional case (Lillicrap et al.)
buffer_size: 1000000        # replay buffer size 10^6 (Lillicrap et al.)
hidden: [400, 300]          # two hidden layers, ReLU, low-dimensional case (Lillicrap et al.)
ou_theta: 0.15              # Ornstein-Uhlenbeck exploration noise (Lillicrap et al.)
ou_sigma: 0.2               # (Lillicrap et al.), relative to the half-width of the action box
warmup_steps: 0             # updates start as soon as the buffer holds one minibatch
# Update-to-data ratio: gradient steps per first-episode transition added to the buffer.
# Lillicrap et al. take 1; 0.03 (750 updates per pixelworld iteration) is what a CPU sweep can
# afford (docs/method.md, "Defaults").
updates_per_step: 0.03
# Replay storage of observation and ("next", "observation"): auto stores them as int8 when the
# task declares integer observations in the int8 range (pixelworld's image codes) and float32
# otherwise; true / false force it. Every write is checked to round-trip exactly, so a value
# int8 cannot hold stops the run, never rounded (docs/method.md, "Defaults").
compact_observations: auto
# Speed (docs/method.md, "Defaults"): Adam's moments of rarely active pixel weights decay into
# subnormal floats, on which the CPU is slow; the fused kernel runs the same update in one pass,
# and flushing subnormals to 0 (below 1.2e-38, far under any value the update can resolve)
# removes the slowdown.
fused_adam: true
flush_denormal: true
