# A small, quick spec that shows every feature: 4 tabletop scenes orbited by the camera under
# normal, dim and dark light, seen through the Azure Kinect model; ~10 s on a 2-core CPU.
#   synth validate scene_specs/demo.yaml
#   synth generate scene_specs/demo.yaml --out out/demo
version: 1
dataset:
  name: demo
  scenes: 4
  frames_per_scene: 6
  seed: 7
  test_fraction: 0.25

camera:
  preset: azure_kinect_720p      # DTTD's colour camera: intrinsics + 8 rational distortion coefficients
  resolution: [640, 360]         # scaled from 1280x720 to keep the demo quick

sensor: azure_kinect_nfov_unbinned   # DTTD's depth mode: ToF noise, invalid pixels, SDK alignment (or: ideal)
backend: raster                  # the fast single-pass rasteriser; also: pyrender, blender

objects:
  - assets: [cheez-it_box, mustard, tomato_can, pink_expo_marker]
    count: [1, 2]
  - assets: all                  # then up to 3 more distinct objects from the whole library
    count: [1, 3]

placement:
  mode: tabletop                 # stable resting poses on the table, collision-free
  spread: 0.25
  min_gap: 0.01

camera_motion:
  mode: orbit                    # a smooth half-circle per scene, like DTTD's cart captures
  distance: [0.7, 1.1]
  height: [0.35, 0.6]
  sweep_deg: 180

background:
  table: {size_x: [0.9, 1.3], size_y: [0.6, 0.9], height: 0.75}
  walls_probability: 0.75        # otherwise the environment map shows behind the table
  room: {half_size: [1.8, 2.6], height: 2.6}
  environment: all               # CC0 HDRIs from the bpy wheel (assets/environments)

lighting:
  preset: [normal, dim, dark]    # DTTD's three conditions, one per scene
  kelvin: [3000, 6500]

materials:
  roughness: [0.4, 0.8]
  specular: [0.1, 0.4]
  hue_jitter: 0.02
  value: [0.9, 1.1]

outputs:
  jpeg_quality: 90
  visibility: true               # visible fraction per object (amodal passes)
  amodal_masks: true             # NNNNN_amodal_<id>.png
