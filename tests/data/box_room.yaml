# Test room with known geometry (metres): 6 x 6 m, one axis-aligned box, one cylinder.
# Box: centre (4.0, 3.0), 1.0 x 2.0 m -> west face x = 3.5 for y in [2, 4], corners (3.5, 2.0), (3.5, 4.0).
# Cylinder: centre (2.0, 4.8), radius 0.3 m.  Perimeter walls: the room's edges x = 0, x = 6, y = 0, y = 6.
name: box_room
size: [6.0, 6.0]
wall_thickness: 0.1
obstacle_height: 1.0
boxes:
  - [4.0, 3.0, 1.0, 2.0, 0.0]
  - [1.5, 1.2, 0.6, 0.4, 0.5]
cylinders:
  - [2.0, 4.8, 0.3]
tasks:
  trials:
    - - [1.0, 0.6, 0.0, 3.05, 0.6]
      - [1.03, 3.0, 3.141592653589793, 1.0, 5.5]
  validation:
    - [1.0, 0.6, 0.0, 3.05, 0.6]
    - [2.5, 3.0, 0.0, 2.5, 5.5]
    - [5.5, 5.5, 0.0, 0.5, 0.5]
