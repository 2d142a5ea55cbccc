rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 1299780000
  starting_time:
    nanoseconds_since_epoch: 1767225599999800000
  message_count: 3904
  topics_with_message_count:
    - topic_metadata:
        name: /controller_state
        type: msg_defs/msg/ControllerState
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_34f760db6bfd4ec827ce1de9c6a9e4ee68c0fffc0710f8582a304cc1645a69f0
      message_count: 1300
    - topic_metadata:
        name: /setpoint
        type: std_msgs/msg/Float64
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
      message_count: 1300
    - topic_metadata:
        name: /displacement
        type: msg_defs/msg/StampedScalar
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: best_effort
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_bf10b966295e46dbb10adf1dd8c803466e92be2ac94a8e353793610fe02c1839
      message_count: 1300
    - topic_metadata:
        name: /hysteresis_metrics
        type: msg_defs/msg/HysteresisMetrics
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_facae030a55be3a7240bc5ad880ec6f0c7b2ac27db936e3f6c7dd90212f01f13
      message_count: 4
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - sample_bag.mcap
  files:
    - path: sample_bag.mcap
      starting_time:
        nanoseconds_since_epoch: 1767225599999800000
      duration:
        nanoseconds: 1299780000
      message_count: 3904
  custom_data: ~
  ros_distro: jazzy
