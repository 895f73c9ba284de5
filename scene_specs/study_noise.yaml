# A domain-randomisation study (README "A study: which sensor noise looks like my data?"):
# six variants drawn from ranges; synth sweep-report ranks them against a real dataset.
version: 1
dataset: {name: study, scenes: 1, frames_per_scene: 3, seed: 4}
camera: {preset: azure_kinect_720p, resolution: [320, 180]}
sensor: {name: iphone_lidar, params: {sigma_mm: 1.5, sigma_per_m_mm: 0, depth_width: 320, depth_height: 180}}
backend: raster
objects: [{assets: all, count: [3, 4]}]
placement: {mode: tabletop, spread: 0.2}
camera_motion: {mode: random_views, distance: [0.6, 0.9], elevation_deg: [30, 60]}
sweep:
  mode: random
  variants: 6
  seed: 5
  axes:
    sensor.params.sigma_mm: {log_uniform: [0.3, 5.0]}     # the depth noise scale (mm)
    lighting.intensity: [0.5, 2.0]                          # uniform
    materials.hue_jitter: {choices: [0, 0.02, 0.05]}
    materials.value: {choices: [[0.9, 1.0], [0.7, 1.0], [0.5, 1.0]]}
  zip: [[materials.hue_jitter, materials.value]]            # one draw picks both
