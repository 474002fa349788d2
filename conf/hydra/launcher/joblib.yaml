# Parallel jobs on one machine (hydra-joblib-launcher): one process per job.
#   python -m psp.train -m +experiment=individual human=Duke,Ella,Fats,Glenn,Jeduk hydra/launcher=joblib
# Keep n_jobs x num_threads <= the machine's cores (each job sets torch threads = num_threads).
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2                 # concurrent jobs; -1 = one per CPU
backend: null             # null = chosen from prefer / require (loky processes)
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
