# Topic map for `tdsg bag convert --map config/bag_map_camera.yaml` of a bag recorded with
# `tdsg collect --camera`: the state vector plus the camera's frames as the dataset's `images`
# (uint8 [N, H, W, 3], docs/cameras.md). A source of type sensor_msgs/msg/Image or
# CompressedImage is an image source: held like a secondary source, never the first one.
observation:
  - topic: /tdsg/observation
    type: std_msgs/msg/Float64MultiArray
    fields: [data]
  - topic: /camera/image_raw
    type: sensor_msgs/msg/Image
    # resize: [64, 64]     # optional: every frame resized to [height, width]
action:
  topic: /tdsg/command
  type: std_msgs/msg/Float64MultiArray
  fields: [data]
episode: /tdsg/episode
gap: 1.0
staleness: 0.1
min_length: 2
