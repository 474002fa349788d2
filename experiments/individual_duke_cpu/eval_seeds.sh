#!/bin/bash
# usage: [SEEDS="12345 1000 2000 3000 4000 5000"] [FILTER=with] experiments/individual_duke_cpu/eval_seeds.sh \
#            runs/<run> NAME LAMBDA [MORE_LAMBDAS [POOL]]
# 200 episodes per seed with the forward-step filter + 0.5 mm at LAMBDA (and MORE_LAMBDAS, e.g. "[4,12]", on the
# same episodes); POOL, e.g. "[runs/B]", pools those runs' ensembles into the filter. FILTER=both adds the
# unfiltered policy. Writes runs/evalgrid/NAME/<seed>/fs05; then: grid_table.py NAME (pooled over the seeds).
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MPLBACKEND=Agg WANDB_MODE=offline PSP_EXAMPLE_DATA=${PSP_EXAMPLE_DATA:-}
RUN=$1; NAME=$2; LAMBDA=$3; MORE=${4:-[]}; POOL=${5:-[]}
for seed in ${SEEDS:-12345 1000 2000 3000 4000 5000}; do
  .venv/bin/python -m psp.evaluate run=$RUN seed=$seed figures=false filter=${FILTER:-with} \
     safety.margin_mode=forward_step safety.margin=0.5 safety.lmbda=$LAMBDA "lambdas=$MORE" "pool=$POOL" \
     hydra.run.dir=runs/evalgrid/$NAME/$seed/fs05 || exit 1
done
