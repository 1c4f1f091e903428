# The cell's geometry, from which `fivebar-synth path` builds the desired path (Section 2.1).
# Defaults: the paper's Table 1 (crate and packages) and the key geometry of its Table 2.
# Frame: the paper's XOY, mm: origin at the crate's top-left corner, x right, y up, the rim at y = 0.
crate_length_mm: 565.0     # e1
crate_width_mm: 365.0      # e2, along x: the columns lie side by side across it
crate_height_mm: 330.0     # e3
package_length_mm: 180.0   # e4
package_width_mm: 180.0    # e5, along x
package_height_mm: 60.0    # e6
columns: 2                 # M at the centre of the column nearest P, N at the farthest
pick_x_mm: 655.0           # P's x, beside the crate
conveyor_height_mm: 0.0    # the conveyor surface above the rim; P is the package's top face on it
lift_height_mm: 258.4      # the top of the transfer arc above the rim (Table 2's highest point)
release_height_mm: 0.0     # the cup's height at M and N above the rim (the paper releases at the rim)
lift_angle_deg: 58.0       # leaving P (at least 45, item 2); Table 2's first step rises at 58 deg
points_per_subcycle: 36    # points of P -> M -> P (and of P -> N -> P)
