"""The multi-UAV simulator behind `rsdfm simulate`: an AirCo-MultiTasks-style stand-in dataset.

Pipeline per scene (everything drawn from ``numpy.random.default_rng([seed, scene index])``):

- :mod:`rsdfm.sim.town` — a procedural town around a 4-way junction, a T-junction or a straight
  roadside: lanes, markings, sidewalks, zebras, grass and plazas in a 0.1 m ground raster; buildings
  (fronting the roads, with windows and rooftop structures) and trees as box meshes; baked shadows.
- :mod:`rsdfm.sim.traffic` — vehicles (cars, SUVs, vans, trucks, buses), bicycles and pedestrians:
  lane paths with turns, IDM car following, traffic lights, zebra crossings, 2 Hz keyframes.
- :mod:`rsdfm.sim.uavs` — the swarm: by default 5 UAVs at 30/30/30/50/70 m around the shared area,
  each looking at it from its own direction (70° horizontal FoV), hovering with small drift.
- :mod:`rsdfm.sim.render` — numpy renderer: analytic ground ray casting, z-buffered scan conversion of
  box faces, Lambert shading, haze and sensor noise; depth and per-agent instance buffers give the
  per-view visibility of every annotation.
- :mod:`rsdfm.sim.nuscenes_writer` — the nuScenes table layout, every UAV a camera of one sample: ours,
  or Air-Co-Pred's (``--layout aircopred``: DHD's dataset, 4 UAVs at 50 m on one rig, LIDAR_TOP, sweeps,
  10⁷ ticks per second, DHD's ``splits.py``).

Commands: ``rsdfm simulate --out DIR --scenes N --frames T --seed S [--layout rsdfm|aircopred]
[--image-size WxH] [--uav-heights 30,30,30,50,70] [--val-fraction F] [--write-depth]`` writes a dataset;
``rsdfm simulate --benchmark N --image-size WxH`` times N frames without writing anything.
"""
