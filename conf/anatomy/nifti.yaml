# A patient's CT segmentation (NIfTI label map) as the anatomy (keys = keywords of
# psp.anatomy.library.imported_instances and psp.anatomy.nifti.load_nifti_anatomy):
#   python -m psp.train +experiment=individual anatomy=nifti anatomy.path=SEG.nii.gz \
#       anatomy.ct_path=CT.nii.gz human=patient
# `humans` holds the one name the instances carry (what human= refers to).
_target_: psp.anatomy.library.imported_instances
source: nifti
humans: [patient]
path: null                      # required: the label map (.nii / .nii.gz)
ct_path: null                   # optional CT in HU on the same grid: skin from HU > -500
label_map: totalsegmentator_v1  # preset name (totalsegmentator_v1 | totalsegmentator_v2) or a YAML path
levels: [L1, L2, L3, L4, L5]
sides: [left, right]
spacing: 1.0                    # mm, simulation grid (1 mm keeps the CPU simulator fast)
cortex_mm: 1.0                  # cortical shell thickness derived from each vertebra mask
cache: true                     # planner cache
