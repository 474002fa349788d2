# TotalSegmentator v2, task "total" (117 classes). Label values from TotalSegmentator's
# class map (map_to_binary.py, "total" in v2.x); see docs/data.md.
# Roles as in totalsegmentator_v1.yaml. v2 labels the spinal cord (79, no-go); it ends near
# L1-L2, so the canal is still taken from the hole of each vertebral ring as well.
# Any other non-zero label (anything not named here) is free tissue inside the body.
name: totalsegmentator_v2
vertebrae: {L1: 31, L2: 30, L3: 29, L4: 28, L5: 27}
bone:
  - 25   # sacrum
  - 26   # vertebrae_S1
  - 32   # vertebrae_T12
  - 33   # vertebrae_T11
  - 34   # vertebrae_T10
muscle:
  - 80   # gluteus_maximus_left
  - 81   # gluteus_maximus_right
  - 82   # gluteus_medius_left
  - 83   # gluteus_medius_right
  - 84   # gluteus_minimus_left
  - 85   # gluteus_minimus_right
  - 86   # autochthon_left (paraspinal)
  - 87   # autochthon_right
  - 88   # iliopsoas_left
  - 89   # iliopsoas_right
no_go:
  - 1    # spleen
  - 2    # kidney_right
  - 3    # kidney_left
  - 4    # gallbladder
  - 5    # liver
  - 6    # stomach
  - 7    # pancreas
  - 8    # adrenal_gland_right
  - 9    # adrenal_gland_left
  - 10   # lung_upper_lobe_left
  - 11   # lung_lower_lobe_left
  - 12   # lung_upper_lobe_right
  - 13   # lung_middle_lobe_right
  - 14   # lung_lower_lobe_right
  - 18   # small_bowel
  - 19   # duodenum
  - 20   # colon
  - 21   # urinary_bladder
  - 22   # prostate
  - 23   # kidney_cyst_left
  - 24   # kidney_cyst_right
  - 51   # heart
  - 52   # aorta
  - 62   # superior_vena_cava
  - 63   # inferior_vena_cava
  - 64   # portal_vein_and_splenic_vein
  - 65   # iliac_artery_left
  - 66   # iliac_artery_right
  - 67   # iliac_vena_left
  - 68   # iliac_vena_right
  - 75   # femur_left
  - 76   # femur_right
  - 77   # hip_left
  - 78   # hip_right
  # rib_left_1..12 = 92..103, rib_right_1..12 = 104..115
  - [92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103]
  - [104, 105, 106, 107, 108, 109, 110, 111, 112, 113, 114, 115]
spinal_cord: 79
discs: null
