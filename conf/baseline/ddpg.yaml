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
# Lillicrap et al.: 1 per environment step, i.e. 25,000 updates per pixelworld iteration
# (25 episodes x 1000 steps). Measured on this project's 2 shared CPU cores (one torch thread,
# the other core busy): one update (batch 64, 400-300 nets, TorchRL DDPGLoss + SoftUpdate + the
# two Adams) costs 10-13 ms (11.4 ms in a full pixelworld iteration), so 1.0 would cost ~285 s
# of updates per iteration (~4 h per 50-iteration run). 0.03 = 750 updates, ~8.6 s per
# iteration, within the ~10 s budget chosen for the 20-trial sweeps. Two torch threads on the
# shared cores made each update 75-570 ms: run DDPG with one thread (OMP_NUM_THREADS=1).
updates_per_step: 0.03
# Replay storage of observation and ("next", "observation"): auto stores them as int8 when the
# task declares integer observations in the int8 range (pixelworld with pixel_noise 0: its image
# codes) and float32 otherwise; true / false force it. int8 makes a 10^6-transition pixelworld
# buffer 0.84 GiB instead of 3.3 GiB (the 2 GB memory target); every write is checked to
# round-trip exactly, so a value int8 cannot hold stops the run with an error, never rounded.
compact_observations: auto
