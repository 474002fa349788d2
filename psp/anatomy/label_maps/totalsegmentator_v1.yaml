# TotalSegmentator v1, task "total" (104 classes). Label values from TotalSegmentator's
# class map (map_to_binary.py, "total" in v1.x); see docs/data.md.
# Which structure becomes which psp tissue (method section 1):
#   vertebrae   -> the lumbar levels to import (cortical shell + cancellous core, one grid each)
#   bone        -> the other vertebrae (T12.., sacrum): cortex + cancellous too, never a target
#   muscle      -> preserve (2)
#   no_go       -> no-go (5): organs, great vessels, bowel, and the bones a pedicle-screw path
#                  must never cross (pelvis, femurs, ribs), so they are obstacles and cannot be
#                  mistaken for the target vertebra
#   spinal_cord -> no-go (5); v1 has none, so the canal comes from the hole of each vertebral ring
#   discs       -> preserve (2); v1 has none, so discs are derived between the vertebral bodies
# Any other non-zero label (anything not named here) is free tissue inside the body.
name: totalsegmentator_v1
vertebrae: {L1: 22, L2: 21, L3: 20, L4: 19, L5: 18}
bone:
  - 23   # vertebrae_T12
  - 24   # vertebrae_T11
  - 25   # vertebrae_T10
  - 92   # sacrum
muscle:
  - 94   # gluteus_maximus_left
  - 95   # gluteus_maximus_right
  - 96   # gluteus_medius_left
  - 97   # gluteus_medius_right
  - 98   # gluteus_minimus_left
  - 99   # gluteus_minimus_right
  - 100  # autochthon_left (paraspinal)
  - 101  # autochthon_right
  - 102  # iliopsoas_left
  - 103  # iliopsoas_right
no_go:
  - 1    # spleen
  - 2    # kidney_right
  - 3    # kidney_left
  - 4    # gallbladder
  - 5    # liver
  - 6    # stomach
  - 7    # aorta
  - 8    # inferior_vena_cava
  - 9    # portal_vein_and_splenic_vein
  - 10   # pancreas
  - 11   # adrenal_gland_right
  - 12   # adrenal_gland_left
  - 13   # lung_upper_lobe_left
  - 14   # lung_lower_lobe_left
  - 15   # lung_upper_lobe_right
  - 16   # lung_middle_lobe_right
  - 17   # lung_lower_lobe_right
  - 51   # iliac_artery_left
  - 52   # iliac_artery_right
  - 53   # iliac_vena_left
  - 54   # iliac_vena_right
  - 55   # small_bowel
  - 56   # duodenum
  - 57   # colon
  - 104  # urinary_bladder
  - 88   # femur_left
  - 89   # femur_right
  - 90   # hip_left
  - 91   # hip_right
  # rib_left_1..12 = 58..69, rib_right_1..12 = 70..81
  - [58, 59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69]
  - [70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81]
spinal_cord: null
discs: null
