"""Physical constants shared by the controller's nominal model and the simulator (declared once)."""

GRAVITY_MPS2 = 9.81  # the paper's g (Simulink's default); everything uses this one value
# beyond any accelerometer's full scale (high-g MEMS: +-200 g) and any flight's: only a broken sensor or
# simulator reads more (a rigid touchdown at 0.6 m/s already reads 64 g in one 1 ms step: not refused)
ACCEL_RANGE_MPS2 = 2000.0
POSITION_LIMIT_M = 1.0e5  # farther from the local origin than any flight of this vehicle (guards, missions)
