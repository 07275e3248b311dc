# The fleet for fenced.plan: one UAV at the home position.
dimensions: 2
safety_margin: 1.0
planning: {dt: 1.0, horizon: 10, waypoint_tolerance: 1.0}
vehicles:
  - {id: uav1, start: [0, 0], v_max: 5.0, a_max: 2.5}
