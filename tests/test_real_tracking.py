"""The compensator fitted on the real identification run, checked on the real tracking run (Test_Vi_Do_Di.dat).

Test_Vi_Do_Di.dat (200 Hz, no header): column 9 the desired displacement (±20 µm, relative), column 1 the
voltage applied, column 5 the sensor.  Rows 1-7432 are uncompensated (the voltage is 0.0797 V/µm times the
desired plus 1.83 V); from row 7433 their own PI compensator computed the voltage.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.hysteresis import PIFit
from piezo_ident.io.recording import load_axis_data, read_recording

TS = 0.005
COMPENSATED = slice(7432, None)


@pytest.fixture(scope="module")
def real():
    from conftest import REAL_DATA_DIR

    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real recordings not available at {REAL_DATA_DIR}")
    ident = load_axis_data(REAL_DATA_DIR / "Model_Vi_Do.dat", "y", input_col="1", output_col="5",
                           sample_time_s=TS)
    test = read_recording(REAL_DATA_DIR / "Test_Vi_Do_Di.dat", sample_time_s=TS, columns=["1", "5", "9"])
    return ident, test, {}


def _fit(real, delay) -> PIFit:
    ident, _, fits = real
    if delay not in fits:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always", PiezoIdentWarning)
            fits[delay] = PIFit(delay=delay, start_s=1.0, voltage_limits_v=(0.0, 3.6)).fit(
                ident.input_v, ident.output_um, TS)
        fits[delay].warnings = [str(w.message) for w in seen]
    return fits[delay]


def test_the_delay_of_the_real_run_is_warned_as_poorly_determined(real):
    # measured: delays 2..6 samples within 1 % of the best residual; the authors assume at most 1
    f = _fit(real, "auto")
    assert any("delay is poorly determined" in w for w in f.warnings)
    lo, hi = f.delay_range_
    assert lo <= f.model_.delay_samples <= hi and hi - lo >= 2
    assert not any("delay is poorly determined" in w for w in _fit(real, 1).warnings)


@pytest.mark.parametrize("delay, max_mv", [("auto", 110.0), (1, 45.0)])
def test_compensator_on_the_desired_trajectory_gives_their_voltage(real, delay, max_mv):
    test = real[1]
    f = _fit(real, delay)
    comp = f.model_.inverse()
    desired, applied = test["9"], test["1"]
    # the desired trajectory is relative: the compensator needs it in the sensor's coordinate
    centres = np.arange(-100.0, -92.0, 0.05)
    rms = [np.sqrt(np.mean((comp.output(desired + c)[COMPENSATED] - applied[COMPENSATED]) ** 2)) for c in centres]
    best = int(np.argmin(rms))
    # measured here: 97.5 mV RMS with the auto delay (4 samples), 39.6 mV with their 1-sample lag,
    # of a 3.34 V span; the centre -95.6 / -95.75 µm
    assert rms[best] * 1e3 < max_mv
    assert -97.0 < centres[best] < -94.5
    u_ff = comp.output(desired + centres[best])
    assert np.corrcoef(u_ff[COMPENSATED], applied[COMPENSATED])[0, 1] > 0.995


def test_held_out_on_the_uncompensated_tracking_run(real):
    test = real[1]
    f = _fit(real, "auto")
    rows = slice(0, 3100)
    met = f.evaluate(test["1"][rows], test["5"][rows], TS, start_s=1.0)
    # measured here: 2.05 % RMS, 3.98 % max of range (a straight line: 2.90 / 6.18 %)
    assert met.rms_error_pct < 2.3 and met.max_error_pct < 4.5
    assert met.rms_error_pct < met.line_rms_error_pct
