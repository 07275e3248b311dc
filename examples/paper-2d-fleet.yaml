# The fleet of the paper's mission (examples/paper-2d.yaml) for `skein import`:
#   skein import examples/paper-2d.plan --fleet examples/paper-2d-fleet.yaml --out paper-2d-geo.yaml
# The .plan gives the waypoints, the origin (its planned home, near PX4 SITL's default
# home) and the obstacles (its exclusion fences); this file gives the rest.
name: paper-2d
dimensions: 2
safety_margin: 1.0        # vehicle radius + tracking error [m]
min_separation: 4.0       # between UAVs [m]

planning:
  dt: 1.0
  horizon: 10
  budget: 0.5
  speed_sides: 16
  accel_sides: 16
  line_of_sight_tests: 4
  waypoint_tolerance: 1.0

assignment:
  return_to_start: false
  method: auto

weights:
  assignment: 0.1

# Starts as WGS-84 points [lat, lon, alt AMSL] (metres, e.g. start: [0, 20], work too).
vehicles:
  - {id: uav1, start: {geo: [47.397921877, 8.545594, 488.0]}, v_max: 5.0, a_max: 2.5}
  - {id: uav2, start: {geo: [47.3982366616, 8.545594, 488.0]}, v_max: 5.0, a_max: 2.5}
  - {id: uav3, start: {geo: [47.3985514463, 8.545594, 488.0]}, v_max: 5.0, a_max: 2.5}
  - {id: uav4, start: {geo: [47.3988662309, 8.545594, 488.0]}, v_max: 5.0, a_max: 2.5}
