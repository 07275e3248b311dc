# One UAV, a wall it does not know about until its sensor sees it (range 20 m).
# The assignment and the first plans go straight through; once the wall is seen the
# planner includes it, the cost maps are rebuilt, and the UAV turns around its end.
# This is the paper's case for a receding horizon.
name: unknown-obstacle
dimensions: 2
safety_margin: 1.0
sensor_range: 20.0

planning:
  dt: 1.0
  horizon: 10
  budget: 0.5
  waypoint_tolerance: 1.0

vehicles:
  - {id: uav1, start: [0, 0], v_max: 5.0, a_max: 2.5}

waypoints:
  - {id: goal, position: [120, 0]}

obstacles:
  - {id: wall, min: [55, -25], max: [60, 12], known: false}
  - {id: rock, min: [20, 15], max: [35, 30]}
