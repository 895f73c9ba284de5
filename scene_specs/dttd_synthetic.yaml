# DTTD-style training set: 20,000 frames of the ten objects at 1280x720 through a model of
# DTTD's Azure Kinect colour camera (with its real lens distortion), 0.7-1.5 m views,
# normal/dim/dark lighting, real background geometry behind the objects.
#   synth generate scene_specs/dttd_synthetic.yaml --out out/dttd_synthetic
#   synth generate scene_specs/dttd_synthetic.yaml --out out/first300 --frames 300
version: 1
dataset:
  name: dttd_synthetic
  scenes: 1000
  frames_per_scene: 20
  seed: 2023
  test_fraction: 0.1

camera:
  preset: azure_kinect_720p      # fx 614.8, fy 614.7, cx 638.1, cy 368.8 + 8 distortion coefficients

sensor: azure_kinect_nfov_unbinned
backend: raster

objects:
  - assets: all
    count: [3, 5]

placement:
  mode: tabletop
  spread: 0.3
  min_gap: 0.005

camera_motion:
  mode: random_views
  distance: [0.7, 1.5]
  elevation_deg: [15, 65]
  roll_deg: [-10, 10]

background:
  walls_probability: 0.85
  environment: all

lighting:
  preset: [normal, dim, dark]

materials:
  roughness: [0.4, 0.8]
  specular: [0.1, 0.4]
  hue_jitter: 0.0
  value: [0.9, 1.1]

outputs:
  jpeg_quality: 90
  visibility: true
  amodal_masks: false
