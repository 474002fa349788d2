# Safety ensemble (K heads regressing l_safe in mm, own CNN by default) and the filter.
num_heads: 5
hidden: [128, 128]
activation: elu
share_encoder: false       # true: read the actor's CNN features (detached)
independent_encoders: false  # true: one own CNN per head (a deep ensemble, K x the CNN work)
encoder:                   # own CNN's architecture; a null key takes model.encoder's value
  channels: null           # e.g. safety.encoder.channels=[32,64]
  kernel_sizes: null
  strides: null
  paddings: null
  feature_dim: null
  encoding: null
  embedding_dim: null
  activation: null
obs_key: observation       # observation | observation_fine (the env's finer view, env.fine_obs_shape)
pose_states:               # extra ensemble states around the GS lines each batch (not in the method)
  num_states: 0            # 0 = off: the heads learn from the experience only
  offset_mm: 4.0           # line offset at the GS entry, uniform in a disc of this radius
  tilt_rad: 0.15           # axis tilt from the GS direction
  depth_mm: [-20.0, 60.0]  # tip position along the axis from the GS entry (+ = into bone)
scale_mm: 100.0            # heads predict l_safe / scale_mm; = env l_max
lr: 3.0e-4
max_grad_norm: 1.0
epochs: 1                  # ensemble passes over each batch
expectile: 0.5             # l_safe expectile regressed: 0.5 = mean (MSE); < 0.5 conservative
quantile: null             # l_safe quantile regressed instead (pinball loss), e.g. 0.02; null = squared loss
lmbda: 1.0                 # filter: backward where mean - lmbda * std < margin
margin: 0.0                # mm; 0 = the paper's rule (max_step / true_region: added to the step, a noise buffer)
# constant | max_step (largest forward step over the regions + margin; run-time information only) |
# true_region (ablation: the forward step of the tip's true region + margin, read from the simulator)
margin_mode: constant
source: ensemble           # what the filter reads: ensemble | oracle (privileged: the true l_safe, safety=oracle)
true_side_guard: false     # ablation (reads the true state): back out of side / turning steps, tip out, shaft in bone
filter_during_training: false
eval_lmbdas: []            # extra lambdas evaluated at the end (no retraining)
