# The spec behind tests/test_digest.py: a tiny dataset that passes through every stage
# (a scaled model, tabletop + orbit, walls and environment, lights, Azure Kinect depth model, colour effects with
# motion blur, amodal masks, extra meta). Its per-file sha256 digests are checked in beside it;
# regenerate them (only when output bytes change on purpose, say why in the commit):
#   .venv/bin/python tests/test_digest.py --update
version: 1
dataset: {name: dg, scenes: 2, frames_per_scene: 2, seed: 5, test_fraction: 0.5}
camera: {preset: azure_kinect_720p, resolution: [160, 90]}
sensor:
  name: azure_kinect_nfov_unbinned
  params: {motion_blur_shutter: 0.5}
backend: raster
objects:
  - {assets: [cheez-it_box, mustard, cereal_box], count: [1, 2]}
  - {assets: [tomato_can], count: [1, 1], scale: 1.1}    # a scaled model in objects/
placement: {mode: tabletop, spread: 0.2, min_gap: 0.01}
camera_motion: {mode: orbit, distance: [0.7, 0.9], height: [0.35, 0.5], sweep_deg: 90}
background: {walls_probability: 0.5, environment: all}
lighting: {preset: [normal, dim, dark], kelvin: [3000, 6500]}
materials: {roughness: [0.4, 0.8], hue_jitter: 0.02, value: [0.9, 1.1]}
outputs: {jpeg_quality: 90, visibility: true, amodal_masks: true}
