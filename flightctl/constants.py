"""Physical constants shared by the controller's nominal model and the simulator (declared once)."""

GRAVITY_MPS2 = 9.81  # the paper's g (Simulink's default); everything uses this one value
POSITION_LIMIT_M = 1.0e5  # farther from the local origin than any flight of this vehicle (guards, missions)
