# A real cell: four RealSense D415 cameras, fusion, the model and the planner on the vision PC, the Franka on
# the arm PC.
#   vision PC (10.0.0.2):  sculptbot up launch/hardware.yaml --machine vision-pc
#   arm PC    (10.0.0.3):  sculptbot up launch/hardware.yaml --machine arm-pc
# Edit the addresses, the camera serial numbers (`rs-enumerate-devices -s`) and the robot's IP (the FCI
# address of the Franka controller) for your cell, and calibrate the cameras once (fusion needs their poses):
#   sculptbot calibrate --robot cell1 --manual --model MESH --out services/fusion/calibration/hardware.yaml
# Format: sculptbot/runtime/launch.py.
robot: cell1

router:
  listen: [tcp/0.0.0.0:7447]     # reachable from the arm PC
  machine: vision-pc

machines:
  vision-pc:
    listen: [tcp/10.0.0.2:0]
  arm-pc:
    connect: [tcp/10.0.0.2:7447]
    listen: [tcp/10.0.0.3:0]
    no_shm: true                  # separate machines share no memory

# Bandwidth (README, "Cameras"): the frames stay on the vision PC, where fusion reads them. A consumer of
# frames on another machine (a recorder, a viewer, fusion elsewhere) pulls 184 MB/s of raw frames from four
# cameras at 30 Hz, more than 1 GbE carries: give each camera `compression: zstd+jpeg` (32 MB/s measured)
# or `zstd+zstd` (lossless, 64 MB/s) for that.
services:
  - name: arm
    kind: arm
    backend: franky
    config: {host: 172.16.0.2}    # the Franka controller's FCI address, seen from the arm PC
    machine: arm-pc
  # trigger: one capture round per Tick on camera/trigger (the sculpt loop's observe), as fusion expects.
  - {name: cam0, kind: camera, backend: realsense, config: {name: cam0, serial: "000000000000", trigger: true}, machine: vision-pc}
  - {name: cam1, kind: camera, backend: realsense, config: {name: cam1, serial: "000000000001", trigger: true}, machine: vision-pc}
  - {name: cam2, kind: camera, backend: realsense, config: {name: cam2, serial: "000000000002", trigger: true}, machine: vision-pc}
  - {name: cam3, kind: camera, backend: realsense, config: {name: cam3, serial: "000000000003", trigger: true}, machine: vision-pc}
  - name: fusion
    kind: fusion
    config: {calibration: services/fusion/calibration/hardware.yaml}   # the file `sculptbot calibrate` wrote
    machine: vision-pc
  - name: model
    kind: model
    config: {weights: dynamics_rim_w128.pt}   # as in launch/sim.yaml (services/model/MODEL_CARD_dynamics.md)
    machine: vision-pc
  - name: planner
    kind: planner
    machine: vision-pc
