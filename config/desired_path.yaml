# Desired trajectory points of the packing operation (Zhang et al. 2023, Table 2).
# Units: mm. Frame: the paper's XOY frame, origin at the crate's top-left corner, x to the right,
# y up. The crate lies below y = 0; the packages are picked at P (655, 60) from the conveyor.
#
# The double cycle is P -> M -> P (points 1-36) then P -> N -> P (points 37-72). P repeats at the
# sub-cycle boundary (36 and 37) and closes the cycle (72 = 1). Points 1-12 equal 37-48 and points
# 28-36 equal 64-72: both sub-cycles leave and approach P along the same path (Section 2.1, item 4).
subcycles: [[1, 36], [37, 72]]
place_points: {M: 19, N: 55}

# The 20 key points (the mechanism must pass them exactly); the other 52 are secondary points,
# where the crank profile fit may relax the path. Chosen from the geometry of Figure 1b:
#   P        1, 36, 37, 72  the pick point, at both ends of each sub-cycle
#   M, N     19, 55         the place points on the crate's top plane (y = 0)
#   2, 3     38, 39         leaving P: the first two points fix the lift angle (58 deg > 45 deg,
#                           item 2) and keep the package on the shared leave path
#   34, 35   70, 71         approaching P: x = 655 +/- 0.3 mm, the vertical grasp (item 1),
#                           identical in both sub-cycles (item 4)
#   15-18                   the vertical release line x = 272.5 above M (item 1)
#   53, 54                  the vertical release line x = 92.5 above N (item 1)
# The overlap (2, 3, 34, 35 and their copies 38, 39, 70, 71) is keyed in both sub-cycles, so the
# two sub-cycles meet P along one and the same path.
key_points: [1, 2, 3, 15, 16, 17, 18, 19, 34, 35, 36, 37, 38, 39, 53, 54, 55, 70, 71, 72]

points:   # [x_mm, y_mm]  # point number
  - [655.00, 60.00]   # 1
  - [639.43, 85.02]   # 2
  - [623.27, 108.65]   # 3
  - [606.09, 130.26]   # 4
  - [581.64, 155.28]   # 5
  - [552.22, 179.92]   # 6
  - [523.08, 200.81]   # 7
  - [493.44, 219.58]   # 8
  - [458.83, 239.45]   # 9
  - [415.95, 256.56]   # 10
  - [368.54, 258.38]   # 11
  - [324.54, 242.38]   # 12
  - [288.48, 209.03]   # 13
  - [276.21, 174.15]   # 14
  - [272.50, 138.04]   # 15
  - [272.50, 101.13]   # 16
  - [272.50, 67.32]   # 17
  - [272.50, 31.81]   # 18
  - [272.50, 0.00]   # 19
  - [294.35, 27.21]   # 20
  - [315.71, 51.40]   # 21
  - [340.29, 76.45]   # 22
  - [367.88, 102.21]   # 23
  - [399.84, 129.58]   # 24
  - [432.60, 154.11]   # 25
  - [461.09, 172.17]   # 26
  - [492.14, 188.42]   # 27
  - [523.08, 200.81]   # 28
  - [557.56, 208.71]   # 29
  - [600.13, 208.36]   # 30
  - [631.81, 196.23]   # 31
  - [648.43, 172.24]   # 32
  - [653.88, 145.59]   # 33
  - [655.19, 118.96]   # 34
  - [654.88, 92.42]   # 35
  - [655.00, 60.00]   # 36
  - [655.00, 60.00]   # 37
  - [639.43, 85.02]   # 38
  - [623.27, 108.65]   # 39
  - [606.09, 130.26]   # 40
  - [581.64, 155.28]   # 41
  - [552.22, 179.92]   # 42
  - [523.08, 200.81]   # 43
  - [493.44, 219.58]   # 44
  - [458.83, 239.45]   # 45
  - [415.95, 256.56]   # 46
  - [368.54, 258.38]   # 47
  - [324.54, 242.38]   # 48
  - [271.54, 220.50]   # 49
  - [216.23, 198.18]   # 50
  - [166.72, 176.68]   # 51
  - [117.96, 150.98]   # 52
  - [92.50, 105.71]   # 53
  - [92.50, 50.58]   # 54
  - [92.50, 0.00]   # 55
  - [140.02, 27.57]   # 56
  - [182.21, 54.38]   # 57
  - [230.05, 81.40]   # 58
  - [276.14, 105.68]   # 59
  - [327.62, 129.58]   # 60
  - [374.43, 147.36]   # 61
  - [428.89, 167.97]   # 62
  - [476.00, 186.16]   # 63
  - [523.08, 200.81]   # 64
  - [557.56, 208.71]   # 65
  - [600.13, 208.36]   # 66
  - [631.81, 196.23]   # 67
  - [648.43, 172.24]   # 68
  - [653.88, 145.59]   # 69
  - [655.19, 118.96]   # 70
  - [654.88, 92.42]   # 71
  - [655.00, 60.00]   # 72
