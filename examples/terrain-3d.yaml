# Four UAVs visit eight waypoints over rolling hills (a 120 x 100-cell DEM, 10 m cells)
# with a few buildings. The altitude weight keeps them low: they fly through the valleys.
name: terrain-3d
dimensions: 3
safety_margin: 2.0
min_separation: 8.0

planning:
  dt: 1.0
  horizon: 10
  budget: 0.5
  speed_sides: 8
  accel_sides: 8
  line_of_sight_tests: 4
  waypoint_tolerance: 3.0
  line_of_sight_terrain: false  # terrain stays out of the trajectory, not of the aim line
  search_tube: 40.0             # m: each plan stays within 40 m (at step N) of the last one
  terrain_exact_segments: 3     # later segments keep above the terrain under their search box

assignment:
  method: auto

weights:
  assignment: 0.1
  altitude: 0.02

vehicles:
  - {id: uav1, start: [30, 100, 12], v_max: 12.0, a_max: 4.0, climb_max: 4.0, descent_max: 4.0}
  - {id: uav2, start: [30, 400, 12], v_max: 12.0, a_max: 4.0, climb_max: 4.0, descent_max: 4.0}
  - {id: uav3, start: [30, 700, 12], v_max: 12.0, a_max: 4.0, climb_max: 4.0, descent_max: 4.0}
  - {id: uav4, start: [30, 900, 12], v_max: 10.0, a_max: 3.0, climb_max: 3.0, descent_max: 3.0}

waypoints:
  - {id: wp1, position: [250, 200, 20]}
  - {id: wp2, position: [420, 500, 15]}
  - {id: wp3, position: [600, 300, 50]}
  - {id: wp4, position: [800, 150, 40]}
  - {id: wp5, position: [950, 600, 60]}
  - {id: wp6, position: [1100, 900, 15]}
  - {id: wp7, position: [700, 850, 28]}
  - {id: wp8, position: [1100, 300, 25]}

obstacles:                      # buildings
  - {id: tower1, min: [300, 150, 0], max: [330, 185, 60]}
  - {id: tower2, min: [480, 460, 0], max: [520, 520, 45]}
  - {id: hangar, min: [200, 820, 0], max: [280, 860, 25]}
  - {id: mast, min: [1000, 280, 0], max: [1012, 292, 80]}

terrain:
  file: terrain/hills.asc       # ESRI ASCII grid, 120 x 100 cells of 10 m, heights 0-60 m
  clearance: 5.0
  height_step: 4.0
