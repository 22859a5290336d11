# The simulated cell on one machine: `sculptbot up launch/sim.yaml`.
# A router on tcp/127.0.0.1:7447, the world (MPM clay + MuJoCo FR3 serving libfranka on 127.0.0.2),
# the arm service driving that FR3 through the real franky client, four simulated RealSense cameras that
# capture one synchronous round per Tick on camera/trigger, and fusion, which turns each round into a
# 2048-point clay cloud (calibration: services/fusion/calibration/sim.yaml), the model service (latent
# dynamics) and the planner service (one-step MPC over it). Format: sculptbot/runtime/launch.py.
robot: sim

router:
  listen: [tcp/127.0.0.1:7447]

services:
  - name: world
    kind: world
    config: {fidelity: default, robot_host: 127.0.0.2}
  - name: arm
    kind: arm
    backend: franky
    # Faster than a careful real-robot setting: the simulated FR3 has nothing to break.
    config: {host: 127.0.0.2, dynamics_factor: 0.5, gripper_speed: 0.1, realtime: ignore}
  - {name: cam0, kind: camera, backend: sim, config: {name: cam0, trigger: true}}
  - {name: cam1, kind: camera, backend: sim, config: {name: cam1, trigger: true}}
  - {name: cam2, kind: camera, backend: sim, config: {name: cam2, trigger: true}}
  - {name: cam3, kind: camera, backend: sim, config: {name: cam3, trigger: true}}
  - name: fusion
    kind: fusion
  - name: model
    kind: model
    # The model the best learned planner (cem-rim) was measured best with: width 128, trained on 2,000 random
    # and 400 rim grasps (services/model/MODEL_CARD_dynamics.md; reports/sculpt/NOTES.md, "A sharper model").
    # threads: 2: while the planner searches, the world and the cameras wait for it, so the model takes both
    # cores: a cem-rim step in this cell 2.6-3.1 s instead of 3.1-4.3 s (BENCHMARKS.md, "Planning in the
    # running simulated cell").
    config: {weights: dynamics_rim_w128.pt, threads: 2}
  - name: planner
    kind: planner
