# PPO on the raw features (docs/method.md, "Baselines"): python -m rwdr.train baseline=ppo.
# Schulman et al., "Proximal Policy Optimization Algorithms", 2017: Table 3 (MuJoCo) and Sec. 6.1,
# as TorchRL's sota-implementations/ppo (ppo_mujoco.py, utils_mujoco.py) implements them.
# Each iteration is one REPS batch (task.episodes x task.horizon frames); one job per seed.
defaults:
  - base_baseline
  - _self_

name: ppo
lr: 3.0e-4            # Adam step size (Schulman et al., Table 3; TorchRL), constant: no annealing
adam_eps: 1.0e-5      # TorchRL's ppo_mujoco.py
gamma: 0.99           # discount (Schulman et al., Table 3)
gae_lambda: 0.95      # GAE lambda (Schulman et al., Table 3)
clip_epsilon: 0.2     # (Schulman et al., Table 3)
epochs: 10            # passes over each batch (Schulman et al., Table 3)
# Frames per Adam step (Schulman et al., Table 3: 64). The count per pass is sized to the batch:
# ceil(frames / 64), the last minibatch holding the remainder (TorchRL's sampler without
# replacement): LQR 1,250 frames -> 20 a pass, 200 an iteration; pixelworld 25,000 -> 391 a
# pass, 3,910 an iteration, the same 10 x 1/64 Adam steps per frame as the paper's 2,048-frame
# batches (docs/method.md, "Baselines").
minibatch_size: 64
hidden: [64, 64]      # actor and critic, tanh, separate networks (Schulman et al., Sec. 6.1)
critic_coef: 0.25     # TorchRL's config_mujoco.yaml (separate networks: it scales only V's gradient)
entropy_coef: 0.0     # no entropy bonus in the MuJoCo setting (Schulman et al., Sec. 6.1)
