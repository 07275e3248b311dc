# The paper's Figure 9: one UAV, a hill between its start and its goal.
# With this high altitude weight it flies around the hill, low (hidden from radar);
# with a low one it flies over it (compare with `skein plan --altitude-weight 0`).
name: paper-3d-hill
dimensions: 3
safety_margin: 1.0

planning:
  dt: 1.0
  horizon: 10
  budget: 0.5
  speed_sides: 8          # 3D: a latitude/longitude grid of unit vectors
  accel_sides: 8
  line_of_sight_tests: 4
  waypoint_tolerance: 1.5
  line_of_sight_terrain: false  # terrain stays out of the trajectory, not of the aim line

weights:
  altitude: 1.0           # α of eq. 21 [s per metre of altitude per step]

vehicles:
  - {id: uav1, start: [10, 70, 5], v_max: 6.0, a_max: 3.0, climb_max: 3.0, descent_max: 3.0}

waypoints:
  - {id: goal, position: [230, 70, 5]}

terrain:
  clearance: 4.0          # kept above the ground [m]
  height_step: 2.0        # cells merged into boxes over heights rounded up to this [m]
  cell_size: 10.0
  origin: [0, 0]          # south-west corner of the grid [m]
  heights:                # [m], first row is the southernmost
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.7, 0.7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 2.2, 3.4, 3.4, 2.2, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 1, 3.4, 7.8, 11.7, 11.7, 7.8, 3.4, 1, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 2.2, 7.8, 17.8, 26.8, 26.8, 17.8, 7.8, 2.2, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0.7, 3.4, 11.7, 26.8, 40.6, 40.6, 26.8, 11.7, 3.4, 0.7, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0.7, 3.4, 11.7, 26.8, 40.6, 40.6, 26.8, 11.7, 3.4, 0.7, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 2.2, 7.8, 17.8, 26.8, 26.8, 17.8, 7.8, 2.2, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 1, 3.4, 7.8, 11.7, 11.7, 7.8, 3.4, 1, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 2.2, 3.4, 3.4, 2.2, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.7, 0.7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
      - [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
