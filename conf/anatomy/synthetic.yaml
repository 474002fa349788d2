# The built-in procedural humans + gold-standard planner (keys = keywords of
# psp.anatomy.library.build_instances). `humans` is the pool the protocol draws from:
# individual trains and tests on `human`; crossval trains on the others and tests on `holdout`.
# Every anatomy variant (nifti, mesh) must list its `humans` the same way.
_target_: psp.anatomy.library.build_instances
humans: [Duke, Ella, Fats, Glenn, Jeduk]
levels: [L1, L2, L3, L4, L5]
sides: [left, right]
spacing: 1.0     # mm; 1 mm keeps the CPU simulator fast (0.5 mm: about 5x slower)
seed: 0          # procedural generator seed
cache: true      # on-disk cache of grids and gold standards
