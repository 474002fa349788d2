# submitit's local executor: the Slurm code path (pickled job, submitit folder, result files)
# on this machine, one subprocess per job. Used to test the cluster path without a cluster.
#   python -m psp.train -m +experiment=smoke seed=0,1 hydra/launcher=submitit_local
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60
cpus_per_task: 1
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 4
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
