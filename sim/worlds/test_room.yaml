# A 6 m x 4 m room with a pillar and a low box: the hand-written world format.
# boxes: [north_min, north_max, east_min, east_max, down_min, down_max] in local NED metres
# (down is negative above the floor; the floor is at down = 0).
name: test_room
kind: custom
floor: true
ceiling_height_m: 2.5
start: {north_m: 0.5, east_m: 0.0, down_m: -1.0, yaw_rad: 0.0}
route: [straight]
centerline_ne: [[0.5, 0.0], [4.5, 0.0]]
boxes:
  - [-0.2, 6.0, -2.2, -2.0, -2.5, 0.0]   # west wall
  - [-0.2, 6.0, 2.0, 2.2, -2.5, 0.0]     # east wall
  - [-0.2, 0.0, -2.2, 2.2, -2.5, 0.0]    # south wall
  - [5.8, 6.0, -2.2, 2.2, -2.5, 0.0]     # north wall
  - [3.0, 3.4, 0.8, 1.2, -2.5, 0.0]      # pillar
  - [2.0, 2.6, -1.5, -0.7, -0.6, 0.0]    # box 0.6 m tall
