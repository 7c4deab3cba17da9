# A lab-size 8-wire robot: an aluminium-profile frame of 4 m x 3 m x 2.5 m, a box platform
# of 0.3 m x 0.3 m x 0.2 m and 5 kg, 0.05 m swivelling pulleys at the eight frame corners.
#
# Upper pulleys sit on corner brackets at 2.5 m. Their winches stand on the floor outside
# the frame, so each upper cable climbs inward at about 19 degrees from vertical to reach
# its pulley: the swivel axes are tilted, not vertical.
# Lower pulleys sit 0.1 m above the floor. Their winches are bolted to the long side rails,
# 1 m in from the corner, so each lower cable runs along the rail (+x or -x) into its pulley.
# Crossed layout, as lab robots use for rotational stiffness: each upper wire attaches to
# the top corner across the platform in y from its pulley, each lower wire to the bottom
# corner across in x. (Uncrossed, the platform's rotation is barely constrained near the
# workspace edges: the smallest singular value of the wire Jacobian over the workspace
# drops from 0.037 to 0.0006.)
format: wirecal-profile/1
robot: lab-8x4m
label: nominal
platform:
  mass: 5.0
  center_of_mass: [0.0, 0.0, 0.0]
wires:
  - name: w1
    anchor: [2.0, 1.5, 2.5]
    axis: [-0.235702260396, -0.235702260396, 0.942809041582]
    radius: 0.05
    attachment: [0.15, -0.15, 0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w2
    anchor: [-2.0, 1.5, 2.5]
    axis: [0.235702260396, -0.235702260396, 0.942809041582]
    radius: 0.05
    attachment: [-0.15, -0.15, 0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w3
    anchor: [-2.0, -1.5, 2.5]
    axis: [0.235702260396, 0.235702260396, 0.942809041582]
    radius: 0.05
    attachment: [-0.15, 0.15, 0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w4
    anchor: [2.0, -1.5, 2.5]
    axis: [-0.235702260396, 0.235702260396, 0.942809041582]
    radius: 0.05
    attachment: [0.15, 0.15, 0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w5
    anchor: [2.0, 1.5, 0.1]
    axis: [1.0, 0.0, 0.0]
    radius: 0.05
    attachment: [-0.15, 0.15, -0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w6
    anchor: [-2.0, 1.5, 0.1]
    axis: [-1.0, 0.0, 0.0]
    radius: 0.05
    attachment: [0.15, 0.15, -0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w7
    anchor: [-2.0, -1.5, 0.1]
    axis: [-1.0, 0.0, 0.0]
    radius: 0.05
    attachment: [0.15, -0.15, -0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
  - name: w8
    anchor: [2.0, -1.5, 0.1]
    axis: [1.0, 0.0, 0.0]
    radius: 0.05
    attachment: [-0.15, -0.15, -0.1]
    offset: 0.0
    tension: [10.0, 1500.0]
