# `sculptbot up` (one-host mode) starts a router on tcp/127.0.0.1:7447 and the demo services.
# The same file describes a two-machine deployment: `sculptbot up launch/example.yaml --machine lab-pc` on
# the lab PC and `--machine arm-pc` on the arm's PC. As written, both "machines" are this host (loopback
# addresses); on a real network (lab PC 10.0.0.2, arm PC 10.0.0.3) three things change, as in
# launch/hardware.yaml: the router listens on tcp/0.0.0.0:7447, lab-pc gets `listen: [tcp/10.0.0.2:0]`, and
# arm-pc connects to tcp/10.0.0.2:7447 with `listen: [tcp/10.0.0.3:0]`. Format: sculptbot/runtime/launch.py.
robot: demo

router:
  listen: [tcp/127.0.0.1:7447]
  machine: lab-pc

machines:
  # Used only with --machine; one-host mode ignores this section.
  lab-pc: {}
  arm-pc:
    connect: [tcp/127.0.0.1:7447]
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
