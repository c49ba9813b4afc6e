"""The flight controller's pure core: nominal model, ELM network, the composite-learning NN + DO
controller (eq 16-29), guidance (eq 30-33 as corrected) and the quadrotor controller that wires
them.  No I/O, no clocks, no sockets; the same objects run in-process and behind MAVLink."""
