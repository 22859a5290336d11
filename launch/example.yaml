# `sculptbot up` (one-host mode) starts a router on tcp/127.0.0.1:7447 and the demo services.
# The same file describes a two-machine deployment: `sculptbot up launch/example.yaml --machine lab-pc` on
# the lab PC and `--machine arm-pc` on the arm's PC. Format: sculptbot/runtime/launch.py.
robot: demo

router:
  listen: [tcp/127.0.0.1:7447]
  machine: lab-pc

machines:
  # Used only with --machine; one-host mode ignores this section.
  lab-pc: {}
  arm-pc:
    connect: [tcp/127.0.0.1:7447]   # on a real network: the lab PC's address, e.g. tcp/10.0.0.2:7447
    no_shm: true                    # separate machines share no memory

services:
  - name: ticker
    kind: ticker
    config: {period_s: 0.5}
    machine: arm-pc
  - name: doubler
    kind: doubler
    machine: lab-pc
  - name: adder
    kind: adder
    machine: lab-pc
