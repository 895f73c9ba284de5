# Stand-in "real" data for the study example: the study's scene family with a known depth noise
# (sigma_mm 1.2) and other scenes (seed 9). With real captures, use `synth import` output instead.
version: 1
dataset: {name: real, scenes: 1, frames_per_scene: 3, seed: 9}
camera: {preset: azure_kinect_720p, resolution: [320, 180]}
sensor: {name: iphone_lidar, params: {sigma_mm: 1.2, sigma_per_m_mm: 0, depth_width: 320, depth_height: 180}}
backend: raster
objects: [{assets: all, count: [3, 4]}]
placement: {mode: tabletop, spread: 0.2}
camera_motion: {mode: random_views, distance: [0.6, 0.9], elevation_deg: [30, 60]}
