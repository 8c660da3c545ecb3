"""The learner's zero-phase low-pass against scipy.signal (the independent truth)."""
import subprocess
import sys

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt

from controller.lowpass import butter_sos, filtfilt


@pytest.mark.parametrize("order", [2, 4, 6])
@pytest.mark.parametrize("fc", [0.5, 3.0, 25.0, 240.0])
def test_the_design_is_scipys_butterworth(order, fc):
    np.testing.assert_allclose(butter_sos(order, fc, 1000.0),
                               butter(order, fc, fs=1000.0, output="sos"), rtol=0, atol=1e-14)


@pytest.mark.parametrize("fc, padlen", [(3.0, 1000), (10.0, 300), (50.0, 0), (3.0, 3999)])
@pytest.mark.parametrize("compiled", [True, False])
def test_filtfilt_is_scipys_sosfiltfilt(fc, padlen, compiled):
    rng = np.random.default_rng(7)
    x = np.cumsum(rng.normal(size=(4000, 3)), axis=0) + 5.0 * np.sin(np.linspace(0, 9, 4000))[:, None]
    sos = butter(4, fc, fs=1000.0, output="sos")
    ref = sosfiltfilt(sos, x, axis=0, padtype="odd", padlen=padlen)
    got = filtfilt(butter_sos(4, fc, 1000.0), x, padlen, compiled=compiled)
    assert got.shape == x.shape
    assert np.abs(got - ref).max() <= 1e-11 * np.abs(ref).max()
    one = filtfilt(butter_sos(4, fc, 1000.0), x[:, 1], padlen, compiled=compiled)   # 1-D too
    assert np.abs(one - ref[:, 1]).max() <= 1e-11 * np.abs(ref).max()


def test_bad_filters_are_refused():
    with pytest.raises(ValueError, match="expected an even order"):
        butter_sos(3, 10.0, 1000.0)
    with pytest.raises(ValueError, match="0 < fc < fs/2"):
        butter_sos(4, 600.0, 1000.0)
    with pytest.raises(ValueError, match="padlen 10: expected"):
        filtfilt(butter_sos(4, 10.0, 1000.0), np.zeros(10), 10)


def test_learning_from_a_trial_does_not_import_scipy_signal():
    """What the filter is ours for: scipy.signal costs 1.1 s in every process."""
    code = """
import sys, numpy as np
from controller.learning import derivatives
q = np.sin(np.linspace(0, 3, 2000))[:, None] * np.ones(3)
qs, qd, qdd = derivatives(q, 1e-3, 5.0)
assert np.isfinite(qdd).all()
print("scipy.signal" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
