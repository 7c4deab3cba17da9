# An extended crane: an overhead crane carries the weight of the workpiece on its main
# wire, and six side wires from mobile winch units position and orient it. The workpiece
# itself is the platform (2 m x 1.2 m x 0.8 m, 800 kg); its frame is at its centre.
#
# - main: the crane's hoist rope leaves the boom-head sheave (radius 0.3 m) 12 m above the
#   floor; the rope runs along the boom (+x) into the sheave. It hooks onto a lifting eye on
#   top of the workpiece.
# - s1 ... s6: mobile winch units at 60 degree steps on a ring of 6 m around the assembly station. Each
#   unit has a mast with a swivelling pulley (radius 0.08 m) at 3.0 m (s1, s3, s5) or 1.0 m
#   (s2, s4, s6); the cable climbs the mast into the pulley (axis +z). Each side wire goes
#   to a workpiece corner off its own radial line, alternately ahead of and behind it, so
#   that the side wires can turn the workpiece about the vertical (the main wire cannot).
#   The unit positions are surveyed roughly each time the units are moved: these are nominal.
format: wirecal-profile/1
robot: crane-7
label: nominal
platform:
  mass: 800.0
  center_of_mass: [0.0, 0.0, -0.05]
wires:
  - name: main
    anchor: [0.0, 0.0, 12.0]
    axis: [1.0, 0.0, 0.0]
    radius: 0.3
    attachment: [0.0, 0.0, 0.4]
    offset: 0.0
    tension: [500.0, 20000.0]
  - name: s1
    anchor: [6.0, 0.0, 3.0]
    axis: [0.0, 0.0, 1.0]
    radius: 0.08
    attachment: [1.0, 0.6, 0.4]
    offset: 0.0
    tension: [50.0, 3000.0]
  - name: s2
    anchor: [3.0, 5.196, 1.0]
    axis: [0.0, 0.0, 1.0]
    radius: 0.08
    attachment: [1.0, 0.6, -0.4]
    offset: 0.0
    tension: [50.0, 3000.0]
  - name: s3
    anchor: [-3.0, 5.196, 3.0]
    axis: [0.0, 0.0, 1.0]
    radius: 0.08
    attachment: [-1.0, 0.6, 0.4]
    offset: 0.0
    tension: [50.0, 3000.0]
  - name: s4
    anchor: [-6.0, 0.0, 1.0]
    axis: [0.0, 0.0, 1.0]
    radius: 0.08
    attachment: [-1.0, 0.6, -0.4]
    offset: 0.0
    tension: [50.0, 3000.0]
  - name: s5
    anchor: [-3.0, -5.196, 3.0]
    axis: [0.0, 0.0, 1.0]
    radius: 0.08
    attachment: [-1.0, -0.6, 0.4]
    offset: 0.0
    tension: [50.0, 3000.0]
  - name: s6
    anchor: [3.0, -5.196, 1.0]
    axis: [0.0, 0.0, 1.0]
    radius: 0.08
    attachment: [1.0, -0.6, -0.4]
    offset: 0.0
    tension: [50.0, 3000.0]
