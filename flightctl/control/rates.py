"""The control rates a controller is built for (light: no numpy, no network), so a command line can
refuse a rate before anything heavy is imported or any simulator is started."""
from __future__ import annotations


def translational_divider(loop_rate_hz: float, trn_rate_hz: float) -> int:
    """Control steps per step of the translational NN + DO: LOOP_RATE_HZ / TRN_RATE_HZ, which must
    be a whole number >= 1 (ValueError otherwise: the loop would run at another rate than asked)."""
    ratio = float(loop_rate_hz) / float(trn_rate_hz)
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-9 * ratio:
        raise ValueError(f"TRN_RATE_HZ {float(trn_rate_hz):g} does not divide the control rate "
                         f"{float(loop_rate_hz):g} Hz (LOOP_RATE_HZ): the translational loop runs on a "
                         f"whole divider of it")
    return n
