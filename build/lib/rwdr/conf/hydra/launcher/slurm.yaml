# A SLURM cluster through submitit; set partition (and account/qos if your site needs them):
#   python -m rwdr.train -m hydra/launcher=slurm hydra.launcher.partition=gpu seed=range(20)
defaults:
  - submitit_slurm

timeout_min: 240
cpus_per_task: 1
tasks_per_node: 1
mem_gb: 4
nodes: 1
array_parallelism: 64
partition: null
