# The oracle shield (privileged, issue 24): the paper's filter rule with the simulator's true l_safe
# as the mean and 0 as the spread, in place of the ensemble's outputs: backward where l_safe < margin.
# It reads the true state, which the system does not have at run time: an upper bound for any
# distance-based filter, never a run-time filter. Result rows name it "<margin> oracle (privileged)".
# The ensemble still trains as in safety=ensemble; only what the filter reads changes.
# python -m psp.train +experiment=smoke safety=oracle; any run: python -m psp.evaluate run=<run> safety.source=oracle
defaults:
  - ensemble
  - _self_

source: oracle
