# lamp_nav2 parameters (the node declares exactly these; lamp_nav2/params.py holds the same defaults).
# `/**` applies them to the node whatever its namespace (the launch file passes this file to it only).
/**:
  ros__parameters:
    lamp_url: http://127.0.0.1:8000      # the LAMP service
    site_id: sim-small
    api_key: ''                          # read key, where the deployment sets one
    client_id: ''                        # shown in the operators' live view, e.g. amr-07
    level_name: ''                       # the robot's level at start (multi-level sites) ...
    level_topic: ''                      # ... or a std_msgs/String topic that says it
    map_frame: map
    base_frame: base_link                # the start is TF map -> base_link
    via_spacing_m: 2.0                   # options.nav_path_spacing_m (0: the service's default)
    allow_stairs: false                  # may routes climb stairs?
    query_timeout_s: 10.0                # one HTTP request
    retry_total_s: 30.0                  # all retries of one query (connect errors, timeouts, 502/503/504)
    on_not_found: abort                  # found: false -> abort, or ask (the operator)
    transition_service: ''               # std_srvs/Trigger lift/stairs hook; '': ask the operator
    transition_timeout_s: 600.0          # the most a transition or an operator answer may take
    nav_action: navigate_through_poses
    ros_distro: auto                     # goal shape: auto, humble, jazzy, kilted
