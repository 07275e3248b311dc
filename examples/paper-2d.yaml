# The paper's mission (Figures 4 and 8): 4 UAVs, 8 waypoints, 4 obstacles, 2D.
# Units: metres, seconds. Frame: ENU (x east, y north).
name: paper-2d
dimensions: 2
safety_margin: 1.0        # vehicle radius + tracking error [m]; obstacles grow by this
min_separation: 4.0       # between UAVs [m]

planning:
  dt: 1.0                 # step [s]
  horizon: 10             # N [steps]
  budget: 0.5             # wall-clock budget per step [s]
  speed_sides: 16
  accel_sides: 16
  line_of_sight_tests: 4
  waypoint_tolerance: 1.0 # [m]

assignment:
  return_to_start: false
  method: auto

weights:
  assignment: 0.1         # α of eq. 8

vehicles:
  - {id: uav1, start: [0, 20],  v_max: 5.0, a_max: 2.5}
  - {id: uav2, start: [0, 55],  v_max: 5.0, a_max: 2.5}
  - {id: uav3, start: [0, 90],  v_max: 5.0, a_max: 2.5}
  - {id: uav4, start: [0, 125], v_max: 5.0, a_max: 2.5}

waypoints:
  - {id: wp1, position: [85, 25]}
  - {id: wp2, position: [125, 45]}
  - {id: wp3, position: [185, 20]}
  - {id: wp4, position: [80, 100]}
  - {id: wp5, position: [110, 125]}
  - {id: wp6, position: [160, 95]}
  - {id: wp7, position: [190, 140]}
  - {id: wp8, position: [30, 70]}

obstacles:
  - {id: obs1, min: [40, 10],  max: [70, 45]}
  - {id: obs2, min: [95, 60],  max: [130, 82]}
  - {id: obs3, min: [45, 95],  max: [62, 140]}
  - {id: obs4, min: [140, 15], max: [160, 60]}
