# Slurm cluster (hydra-submitit-launcher): every job of a multirun becomes one Slurm array task.
#   python -m psp.train -m +experiment=crossval holdout=Duke,Ella,Fats,Glenn,Jeduk \
#       hydra/launcher=submitit_slurm hydra.launcher.partition=gpu device=cuda
# Resources are per job (one training run or one evaluation). Logs: ${hydra.sweep.dir}/.submitit/
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 720          # minutes per job
cpus_per_task: 4
gpus_per_node: null       # e.g. 1 with device=cuda
tasks_per_node: 1
mem_gb: 32
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
partition: null           # your cluster's partition
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 0        # no automatic re-submission (resume=<run folder> continues a run by hand)
additional_parameters: {}
array_parallelism: 64     # array tasks running at once
setup: null               # shell lines before srun, e.g. ["source .venv/bin/activate"]
