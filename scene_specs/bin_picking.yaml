# Bin picking: all ten objects dropped with a physics engine (PyBullet) into an open box on the
# table, as the BOP challenge's physically based training images do: they lean on each other,
# lie in piles, rest against the walls. One simulation per scene; its 20 frames are random views
# of the same resting objects. The poses written are the simulated resting poses exactly.
#   synth generate scene_specs/bin_picking.yaml --out out/bin_picking --frames 40
#   synth check out/bin_picking          # includes the interpenetration check (<= 2 mm)
version: 1
dataset:
  name: bin_picking
  scenes: 500
  frames_per_scene: 20
  seed: 31
  test_fraction: 0.1

camera:
  preset: azure_kinect_720p

sensor: azure_kinect_nfov_unbinned
backend: raster

objects:
  - assets: all
    count: [6, 10]

placement:
  mode: physics
  support: container             # table | floor | container
  container:
    size: [0.5, 0.4, 0.18]       # outer size (m); it stands on the table
    wall_thickness: 0.012
  pile: false                    # true: every object dropped onto one spot, so that they stack
  drop_height: [0.02, 0.12]      # gap above the highest object when each is released (m)
  physics:
    time_step: 0.004166666666666667   # 240 Hz, fixed
    solver_iterations: 50
    max_time: 6.0                # simulated seconds to come to rest, per drop
    rest_speed: 0.01             # m/s
    redrops: 2                   # then an object that fell out or kept moving is removed (meta says so)

camera_motion:
  mode: random_views
  distance: [0.6, 1.1]
  elevation_deg: [40, 80]        # look into the bin
  roll_deg: [-10, 10]

background:
  walls_probability: 0.85
  environment: all

lighting:
  preset: [normal, dim]

materials:
  roughness: [0.4, 0.8]
  specular: [0.1, 0.4]
  value: [0.9, 1.1]

outputs:
  visibility: true
