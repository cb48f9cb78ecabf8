rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  relative_file_paths:
    - "relabel_10109_x-0329_y+0498.mcap"
  duration:
    nanoseconds: 880000000
  starting_time:
    nanoseconds_since_epoch: 1310529890000000000
  message_count: 49
  topics_with_message_count:
    - topic_metadata:
        name: /arm/episode_info
        type: std_msgs/msg/String
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
      message_count: 1
    - topic_metadata:
        name: /arm/state
        type: adaptive_reach/msg/ArmState
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: RIHS01_1bd91aedb109817aa49a64897df84056ec5ed8ae30526b6a878124067ee30b95
      message_count: 12
    - topic_metadata:
        name: /joint_states
        type: sensor_msgs/msg/JointState
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
      message_count: 12
    - topic_metadata:
        name: /arm/command
        type: adaptive_reach/msg/MuscleCommand
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: RIHS01_a3754868d426b939185395732cd17d3ab03e863f9be8d0da1b0ede60143453f6
      message_count: 12
    - topic_metadata:
        name: /arm/label
        type: adaptive_reach/msg/MuscleCommand
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: RIHS01_a3754868d426b939185395732cd17d3ab03e863f9be8d0da1b0ede60143453f6
      message_count: 12
    - topic_metadata:
        name: /arm/episode_result
        type: adaptive_reach/msg/EpisodeResult
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: RIHS01_e993c602dba9f688e13a2013a376c5a2ee47b7446dc23f2965cf58b733010fbd
      message_count: 0
  compression_format: ""
  compression_mode: ""
  files:
    - path: "relabel_10109_x-0329_y+0498.mcap"
      starting_time:
        nanoseconds_since_epoch: 1310529890000000000
      duration:
        nanoseconds: 880000000
      message_count: 49
  custom_data:
    adaptive_reach.format: adaptive_reach.episode/1
    adaptive_reach.info: "{\"controller\": \"policy\", \"episode_id\": 10109, \"format\": \"adaptive_reach.episode\", \"format_version\": 1, \"kind\": \"dagger_relabel\", \"labeller\": \"nops\", \"params\": {\"alpha\": 1.0, \"beta\": 0.015, \"class\": \"ArmParams\", \"damping\": [[0.05, 0.025], [0.025, 0.05]], \"dt\": 0.002, \"f_max\": [700.0, 382.0, 572.0, 445.0, 159.0, 318.0], \"goal_radius\": 0.01, \"goal_speed\": 0.05, \"i1\": 0.025, \"i2\": 0.045, \"l1\": 0.3, \"l2\": 0.33, \"length_range\": [[1.2, 0.7], [0.7, 1.1], [1.1, 0.6], [0.8, 1.24], [1.1, 0.6], [0.85, 1.2]], \"m2\": 1.1, \"moment_arms\": [[0.04, -0.04, 0.0, 0.0, 0.028, -0.035], [0.0, 0.0, 0.025, -0.025, 0.028, -0.035]], \"muscle_law\": \"linear\", \"q_max\": [2.443460952792061, 2.792526803190927], \"q_min\": [-0.5235987755982988, 0.0], \"s2\": 0.16, \"start_xy\": [0.3, 0.5], \"substeps\": 5, \"t_act\": 0.05, \"t_deact\": 0.066, \"t_max\": 2.0, \"tau_gamma\": 1.0, \"version\": 1}, \"policy_version\": 1, \"steps\": [0, 8, 16, 24, 32, 40, 48, 56, 64, 72, 80, 88], \"target\": [-0.32934072797903224, 0.49812726056200873]}"
  ros_distro: jazzy
