#!/bin/bash
# usage: [FRAMES=2000000] [STOP_FRAMES=1270000] [LIMIT_S=3300] [THREADS=1] \
#            experiments/individual_duke_cpu/refit.sh runs/<policy run> NAME VIEW [overrides...]
# FRAMES sets the schedule (algo.total_frames), STOP_FRAMES where collection stops (algo.stop_frames:
# 1.27 M, where the tenth session's refits stopped at their time limit; run longer they grew less
# cautious), LIMIT_S a time cap on top; STOP_FRAMES=null runs to FRAMES or the time cap.
# A new safety ensemble for a fixed policy (algo.train_policy=false, the SPEC's start poses), with the
# sixth session's best recipe: twice the CNN channels, the 0.1-expectile, 3,200 GS pose states per
# batch up to 5 mm / 0.15 rad off the GS with the tip 5 mm before to 25 mm past the entry, 4 passes
# per batch, the forward-step filter + 0.5 mm. VIEW: "back" (the ensemble reads a second 4 mm view
# centred 16 mm ahead of the tip) or "coarse" (the actor's view). Writes runs/NAME.
# +experiment=individual sets env.mirror_left=true since the eighth session: for a policy trained
# without it (scratch7, align30B, ...) pass env.mirror_left=false (init_from warns otherwise).
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MPLBACKEND=Agg WANDB_MODE=offline PSP_EXAMPLE_DATA=${PSP_EXAMPLE_DATA:-}
POLICY=$1; NAME=$2; VIEW=$3; shift 3
case $VIEW in
  back) VIEWARGS=("env.fine_obs_shape=[32,32,16]" env.fine_obs_cell=4.0 "env.fine_obs_center=[16.0,0.0,0.0]"
                  safety.obs_key=observation_fine) ;;
  coarse) VIEWARGS=() ;;
  *) echo "VIEW must be back or coarse, got $VIEW" >&2; exit 2 ;;
esac
exec .venv/bin/python -m psp.train +experiment=individual human=Duke num_threads=${THREADS:-1} init_from=$POLICY \
    algo.train_policy=false algo.start_align=0 algo.total_frames=${FRAMES:-2000000} algo.stop_frames=${STOP_FRAMES:-1270000} algo.time_limit_s=${LIMIT_S:-3300} \
    env.l_max=30.0 "env.approach_shaping=[0.2,30.0]" algo.gae.gamma=0.995 \
    safety.epochs=4 "safety.encoder.channels=[32,64]" safety.expectile=0.1 \
    safety.pose_states.num_states=3200 safety.pose_states.offset_mm=5.0 safety.pose_states.tilt_rad=0.15 \
    "safety.pose_states.depth_mm=[-5.0,25.0]" safety.margin_mode=forward_step safety.margin=0.5 \
    "${VIEWARGS[@]}" "$@" hydra.run.dir=runs/$NAME
