# Jobs as local processes through submitit (logs under <sweep>/.submitit/).
#   python -m rwdr.train -m hydra/launcher=local seed=0,1
defaults:
  - submitit_local

timeout_min: 240
cpus_per_task: 1
tasks_per_node: 1
mem_gb: 4
nodes: 1
