# The paper's final mechanism (Zhang et al. 2023, Table 11), as published (rounded).
# The synthesis node starts with it when its state_dir holds no earlier result.
# Lengths in mm and angles in rad, in the paper's frame (origin at the crate's top-left corner).
mechanism:
  xA: 270.0
  yA: 381.0
  L1: 176.0     # crank AB
  L2: 325.0     # coupler BC
  L3: 344.0     # BD, on the ternary link BCD
  L4: 417.0     # link DE
  L5: 244.0     # crank FE
  L6: 201.0     # frame AF
  alpha: 2.58   # angle of AF
  beta: 1.46    # angle from BC to BD
  # Assembly modes that reproduce Table 8 (see README): the sign of angle BAC on the first
  # stretch of the cycle for crank AB and for crank FE, and the side of D relative to B->E.
  branch_ab: -1
  branch_fe: -1
  assembly: -1
