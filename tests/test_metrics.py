"""The paper's trial metrics against signals with known answers, and the `phrilab metrics` CLI.

Oracles: constant and piecewise signals integrate exactly; a sinusoid of amplitude A reads A
times the analytic Butterworth gain |H(f)|^2 (bilinear transform, prewarped band edges).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from analysis.metrics import (
    METRIC_KEYS,
    MetricsConfig,
    TrialMetrics,
    find_segments,
    peak_oscillation,
    trial_metrics,
)
from controller import subtask
from controller.errors import InputError
from phrilab.cli import main

KEYS = (
    "mean_f_h_driving_n",
    "mean_v_driving_mps",
    "effort_driving_j",
    "peak_osc_amplitude_contact_mps",
    "peak_osc_frequency_contact_hz",
    "duration_driving_s",
    "duration_contact_s",
    "peak_osc_amplitude_contact_boxcar_mps",
    "peak_osc_amplitude_steady_mps",
)


@dataclass
class Trial:
    """A synthetic trial: idle, Driving, Contact, retract (labelled driving), idle."""

    fs_hz: float = 1000.0
    idle_s: float = 0.5
    driving_s: float = 2.0
    contact_s: float = 4.0
    retract_s: float = 0.5
    t: np.ndarray = field(init=False)
    label: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        # Integer sample counts per phase so every boundary falls on a sample.
        phases_s = (self.idle_s, self.driving_s, self.contact_s, self.retract_s, self.idle_s)
        counts = [round(d * self.fs_hz) for d in phases_s]
        codes = [subtask.IDLE, subtask.DRIVING, subtask.CONTACT, subtask.DRIVING, subtask.IDLE]
        self.label = np.repeat(codes, counts)
        self.t = np.arange(self.label.size) / self.fs_hz

    def mask(self, code: int, run: int = 0) -> np.ndarray:
        """Samples of the run-th run of this label code."""
        edges = np.flatnonzero(np.diff(np.r_[-99, self.label, -99]))
        runs = [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if self.label[a] == code]
        a, b = runs[run]
        m = np.zeros(self.t.size, dtype=bool)
        m[a:b] = True
        return m

    def contact_time(self) -> np.ndarray:
        m = self.mask(subtask.CONTACT)
        return self.t - self.t[m][0]


def butterworth_gain_sq(f_hz: float, fs_hz: float, band=(1.0, 20.0), order: int = 4) -> float:
    """|H(f)|^2 of the digital Butterworth band-pass, from the analog prototype (oracle)."""
    warp = lambda f: 2.0 * fs_hz * np.tan(np.pi * f / fs_hz)  # noqa: E731
    w, lo, hi = warp(f_hz), warp(band[0]), warp(band[1])
    x = (w * w - lo * hi) / (w * (hi - lo))
    return float(1.0 / (1.0 + x ** (2 * order)))


def test_to_dict_has_exactly_the_paper_keys() -> None:
    m = TrialMetrics(*range(len(KEYS)))
    assert tuple(m.to_dict()) == KEYS == METRIC_KEYS
    assert all(isinstance(v, float) for v in m.to_dict().values())


@pytest.mark.parametrize("fs_hz", [500.0, 1000.0])
def test_constant_driving_gives_exact_means_and_effort(fs_hz: float) -> None:
    tr = Trial(fs_hz=fs_hz, driving_s=2.4)
    drv = tr.mask(subtask.DRIVING)
    f_h = np.where(drv, 15.0, -3.0)  # other phases differ, so a boundary error shows
    v = np.where(drv, 0.06, 0.2)
    v = v + np.where(tr.mask(subtask.CONTACT), 0.001 * np.sin(2 * np.pi * 5 * tr.contact_time()), 0)
    m = trial_metrics(tr.t, v, f_h, f_h, tr.label)
    assert m.mean_f_h_driving_n == pytest.approx(15.0, rel=1e-12)
    assert m.mean_v_driving_mps == pytest.approx(0.06, rel=1e-12)
    assert m.effort_driving_j == pytest.approx(15.0 * 0.06 * 2.4, rel=1e-12)  # F v T
    assert m.duration_driving_s == pytest.approx(2.4, rel=1e-12)
    assert m.duration_contact_s == pytest.approx(4.0, rel=1e-12)


def test_effort_takes_the_absolute_value_of_power() -> None:
    tr = Trial(driving_s=2.0)
    drv = tr.mask(subtask.DRIVING)
    first_half = tr.t < tr.t[drv][0] + 1.0
    v = np.where(drv, np.where(first_half, 0.05, -0.05), 0.0)  # the net power is zero
    f_h = np.where(drv, 10.0, 0.0)
    v = v + np.where(tr.mask(subtask.CONTACT), 0.001 * np.sin(2 * np.pi * 5 * tr.contact_time()), 0)
    m = trial_metrics(tr.t, v, f_h, f_h, tr.label)
    assert m.effort_driving_j == pytest.approx(10.0 * 0.05 * 2.0, rel=1e-12)
    assert m.mean_v_driving_mps == pytest.approx(0.0, abs=1e-15)


def test_effort_of_a_sinusoidal_velocity_matches_the_integral() -> None:
    # int_0^T |F0 A sin(2 pi f t)| dt = F0 A T 2/pi over whole periods.
    tr = Trial(fs_hz=1000.0, driving_s=3.0)
    drv = tr.mask(subtask.DRIVING)
    td = tr.t - tr.t[drv][0]
    v = np.where(drv, 0.08 * np.sin(2 * np.pi * 2.0 * td), 0.0)
    f_h = np.where(drv, 25.0, 0.0)
    v = v + np.where(tr.mask(subtask.CONTACT), 0.001 * np.sin(2 * np.pi * 5 * tr.contact_time()), 0)
    m = trial_metrics(tr.t, v, f_h, f_h, tr.label)
    assert m.effort_driving_j == pytest.approx(25.0 * 0.08 * 3.0 * 2 / np.pi, rel=1e-4)


def test_driving_spans_onset_to_contact_including_an_idle_flicker() -> None:
    tr = Trial(driving_s=2.0)
    drv = tr.mask(subtask.DRIVING)
    i0 = np.flatnonzero(drv)[0]
    label = tr.label.copy()
    n_flicker = 100  # 0.1 s labelled idle inside Driving: still Driving time
    label[i0 + 500 : i0 + 500 + n_flicker] = subtask.IDLE
    f_h = np.where(drv, 10.0, 0.0)
    f_h[i0 + 500 : i0 + 500 + n_flicker] = 30.0
    v = np.where(tr.mask(subtask.CONTACT), 0.001 * np.sin(2 * np.pi * 5 * tr.contact_time()), 0.02)
    m = trial_metrics(tr.t, v, f_h, f_h, label)
    assert m.duration_driving_s == pytest.approx(2.0, rel=1e-12)
    assert m.mean_f_h_driving_n == pytest.approx((10.0 * 1.9 + 30.0 * 0.1) / 2.0, rel=1e-12)


def contact_velocity(
    tr: Trial, amp_mps: float, f_hz: float, phase: float = 0.3, noise_mps: float = 0.0
) -> np.ndarray:
    """Feed velocity with a linear drift, a 75 Hz drill component, noise and the oscillation."""
    rng = np.random.default_rng(7)
    tc = tr.contact_time()
    v = (
        0.002  # feed
        + 0.001 * tc  # drift
        + 0.004 * np.sin(2 * np.pi * 75.0 * tc + 1.0)  # drill at 4500 rpm, larger than the signal
        + amp_mps * np.sin(2 * np.pi * f_hz * tc + phase)
        + noise_mps * rng.standard_normal(tc.size)
    )
    return np.where(tr.mask(subtask.CONTACT), v, 0.05)


@pytest.mark.parametrize("fs_hz", [500.0, 1000.0])
@pytest.mark.parametrize("f_hz", [2.0, 3.7, 7.3, 11.9])
@pytest.mark.parametrize("phase", [0.0, 1.2, 2.5])
def test_oscillation_peak_recovers_amplitude_and_frequency(
    fs_hz: float, f_hz: float, phase: float
) -> None:
    tr = Trial(fs_hz=fs_hz, contact_s=4.0)
    v = contact_velocity(tr, 0.0015, f_hz, phase, noise_mps=0.0002)
    m = trial_metrics(tr.t, v, np.ones_like(v), np.ones_like(v), tr.label)
    expected = 0.0015 * butterworth_gain_sq(f_hz, fs_hz)
    assert m.peak_osc_amplitude_contact_mps == pytest.approx(expected, rel=0.02)
    assert m.peak_osc_frequency_contact_hz == pytest.approx(f_hz, abs=0.05)
    # The plain FFT (the paper's wording) against the same analytic sinusoid: its leakage and
    # scalloping are larger than Hann's, hence the wider tolerance.
    assert m.peak_osc_amplitude_contact_boxcar_mps == pytest.approx(expected, rel=0.04)


def test_oscillation_near_the_band_edge_reads_the_filter_gain() -> None:
    # At 17 Hz the forward-backward Butterworth passes only |H|^2 ~ 0.81 of the amplitude.
    fs_hz, f_hz = 1000.0, 17.0
    tr = Trial(fs_hz=fs_hz, contact_s=4.0)
    m = trial_metrics(tr.t, contact_velocity(tr, 0.002, f_hz), *[np.ones(tr.t.size)] * 2, tr.label)
    gain = butterworth_gain_sq(f_hz, fs_hz)
    assert 0.6 < gain < 0.9
    assert m.peak_osc_amplitude_contact_mps == pytest.approx(0.002 * gain, rel=0.02)


def test_boxcar_window_is_the_plain_fft_within_a_few_percent_on_long_segments() -> None:
    tr = Trial(fs_hz=1000.0, contact_s=4.0)
    v = contact_velocity(tr, 0.0015, 7.3, 0.4)
    cfg = MetricsConfig(window="boxcar")
    m = trial_metrics(tr.t, v, np.ones_like(v), np.ones_like(v), tr.label, cfg)
    assert m.peak_osc_amplitude_contact_mps == pytest.approx(0.0015, rel=0.04)
    assert m.peak_osc_frequency_contact_hz == pytest.approx(7.3, abs=0.05)


def test_the_boxcar_key_is_the_plain_fft_whatever_the_window() -> None:
    tr = Trial(fs_hz=1000.0, contact_s=2.5)
    v = contact_velocity(tr, 0.0015, 3.1, 0.4, noise_mps=0.0002)
    ones = np.ones_like(v)
    hann = trial_metrics(tr.t, v, ones, ones, tr.label)
    boxcar = trial_metrics(tr.t, v, ones, ones, tr.label, MetricsConfig(window="boxcar"))
    assert hann.peak_osc_amplitude_contact_boxcar_mps == boxcar.peak_osc_amplitude_contact_mps
    assert boxcar.peak_osc_amplitude_contact_boxcar_mps == boxcar.peak_osc_amplitude_contact_mps
    # Oracle: numpy's rfft of the band-passed segment, normalised by hand (no window).
    from scipy import signal as sps

    seg = v[tr.mask(subtask.CONTACT)]
    sos = sps.butter(4, [1.0, 20.0], btype="bandpass", fs=1000.0, output="sos")
    y = sps.sosfiltfilt(sos, sps.detrend(seg), padtype="even", padlen=1000)
    n_fft = 8 * seg.size  # 20000, a fast length already: the grid the metric uses
    amp = 2 * np.abs(np.fft.rfft(y, n_fft)) / seg.size
    f = np.fft.rfftfreq(n_fft, 1e-3)
    band = (f >= 1.0) & (f <= 20.0)
    assert boxcar.peak_osc_amplitude_contact_mps == pytest.approx(amp[band].max(), rel=1e-9)


def test_the_steady_peak_leaves_out_the_onset_transient() -> None:
    """A ring of 20 mm/s at 2.4 Hz dying out over the first 0.5 s of Contact, over a steady
    1 mm/s at 5 Hz: the steady peak reads the 5 Hz, the plain FFT of the whole run the ring."""
    fs = 1000.0
    tr = Trial(fs_hz=fs, contact_s=3.0)
    tc = tr.contact_time()
    ring = 0.02 * np.exp(-tc / 0.3) * np.sin(2 * np.pi * 2.4 * tc) * (tc < 0.5)
    steady = 0.001 * np.sin(2 * np.pi * 5.0 * tc + 0.7)
    v = np.where(tr.mask(subtask.CONTACT), ring + steady, 0.05)
    ones = np.ones_like(v)
    m = trial_metrics(tr.t, v, ones, ones, tr.label)
    assert m.peak_osc_amplitude_steady_mps == pytest.approx(0.001, rel=0.03)
    later = trial_metrics(  # oracle: the same trial with its first 0.5 s of Contact relabelled
        tr.t,
        v,
        ones,
        ones,
        np.where(tr.mask(subtask.CONTACT) & (tc < 0.5), subtask.DRIVING, tr.label),
    )
    assert m.peak_osc_amplitude_steady_mps == pytest.approx(
        later.peak_osc_amplitude_contact_mps, rel=1e-9
    )
    assert m.peak_osc_amplitude_contact_boxcar_mps > 1.2 * m.peak_osc_amplitude_steady_mps


def test_the_steady_peak_skips_at_most_half_a_short_contact() -> None:
    tr = Trial(fs_hz=500.0, contact_s=0.6)
    v = contact_velocity(tr, 0.001, 6.0)
    ones = np.ones_like(v)
    m = trial_metrics(tr.t, v, ones, ones, tr.label, MetricsConfig(min_contact_s=0.5))
    assert np.isfinite(m.peak_osc_amplitude_steady_mps) and m.peak_osc_amplitude_steady_mps > 0
    with pytest.raises(InputError, match="steady_skip_s"):
        MetricsConfig(steady_skip_s=-1.0)


def test_drill_component_and_drift_are_rejected() -> None:
    tr = Trial(fs_hz=1000.0, contact_s=3.0)
    v = contact_velocity(tr, 0.0, 5.0)  # drift + 75 Hz (4 mm/s) only
    m = trial_metrics(tr.t, v, np.ones_like(v), np.ones_like(v), tr.label)
    assert m.peak_osc_amplitude_contact_mps < 0.004 * 1e-2


def test_retract_after_contact_is_left_out() -> None:
    tr = Trial(fs_hz=1000.0, contact_s=3.0, retract_s=0.8)
    v = contact_velocity(tr, 0.001, 6.0)
    retract = tr.mask(subtask.DRIVING, run=1)
    tr_ = tr.t - tr.t[retract][0]
    v = np.where(retract, -0.1 * np.sin(np.pi * tr_ / 0.8), v)  # 100 mm/s pull-out, ~1 Hz content
    m = trial_metrics(tr.t, v, np.ones_like(v), np.ones_like(v), tr.label)
    assert m.duration_contact_s == pytest.approx(3.0, rel=1e-12)
    assert m.peak_osc_amplitude_contact_mps == pytest.approx(0.001, rel=0.02)


def test_contact_to_the_end_of_the_trial_counts_the_last_sample_period() -> None:
    tr = Trial(fs_hz=500.0, contact_s=2.0)
    end = np.flatnonzero(tr.mask(subtask.CONTACT))[-1] + 1
    v = contact_velocity(tr, 0.001, 6.0)[:end]
    ones = np.ones(end)
    m = trial_metrics(tr.t[:end], v, ones, ones, tr.label[:end])
    assert m.duration_contact_s == pytest.approx(2.0, rel=1e-12)


def test_jittered_sample_times_are_resampled() -> None:
    tr = Trial(fs_hz=1000.0, contact_s=4.0)
    rng = np.random.default_rng(3)
    t = tr.t + rng.uniform(-0.2e-3, 0.2e-3, tr.t.size)  # +-20 % of a period
    tc = t - t[tr.mask(subtask.CONTACT)][0]
    v = np.where(tr.mask(subtask.CONTACT), 0.0015 * np.sin(2 * np.pi * 4.4 * tc), 0.05)
    m = trial_metrics(t, v, np.ones_like(v), np.ones_like(v), tr.label)
    assert m.peak_osc_amplitude_contact_mps == pytest.approx(0.0015, rel=0.02)
    assert m.peak_osc_frequency_contact_hz == pytest.approx(4.4, abs=0.05)


def test_peak_oscillation_works_on_a_batch_of_segments() -> None:
    fs_hz = 500.0
    t = np.arange(round(3 * fs_hz)) / fs_hz
    amps = np.array([[0.001], [0.002], [0.0005]])
    freqs = np.array([[3.0], [6.5], [9.0]])
    v = amps * np.sin(2 * np.pi * freqs * t) + 0.003 * np.sin(2 * np.pi * 75 * t)
    a, f = peak_oscillation(v, fs_hz)
    assert a.shape == f.shape == (3,)
    np.testing.assert_allclose(a, amps[:, 0], rtol=0.02)
    np.testing.assert_allclose(f, freqs[:, 0], atol=0.05)


def test_find_segments_marks_the_first_contact_run_after_driving() -> None:
    d, c, i = subtask.DRIVING, subtask.CONTACT, subtask.IDLE
    seg = find_segments([i, c, i, d, d, i, d, c, c, d, c, i])
    assert (seg.driving_start, seg.contact_start, seg.contact_stop) == (3, 7, 9)


# -- input validation: each bad input raises InputError with a message naming the problem


def _good() -> dict[str, np.ndarray]:
    tr = Trial(fs_hz=500.0, contact_s=2.0)
    v = contact_velocity(tr, 0.001, 5.0)
    return {"t": tr.t, "v": v, "f_h": np.ones_like(v), "f_int": np.ones_like(v), "label": tr.label}


def _set(key: str, i: int, value: float) -> Callable[[dict[str, np.ndarray]], None]:
    def edit(d: dict[str, np.ndarray]) -> None:
        d[key] = d[key].astype(float) if key != "label" else d[key].copy()
        d[key][i] = value

    return edit


BAD_INPUTS: dict[str, tuple[Callable[[dict[str, np.ndarray]], None], str]] = {
    "lengths": (lambda d: d.update(v=d["v"][:-1]), "lengths differ"),
    "time": (_set("t", 300, 0.1), "time is not strictly increasing at sample 300"),
    "repeated time": (lambda d: d.update(t=np.r_[d["t"][:5], d["t"][4:-1]]), "not strictly"),
    "nan": (_set("f_h", 42, np.nan), "f_h is not finite (NaN or inf) at sample 42"),
    "inf": (_set("v", 7, np.inf), "v is not finite"),
    "no driving": (
        lambda d: d.update(label=np.where(d["label"] == 1, 0, d["label"])),
        "no Driving segment",
    ),
    "no contact": (
        lambda d: d.update(label=np.where(d["label"] == 2, 1, d["label"])),
        "no Contact segment",
    ),
    "short contact": (
        lambda d: d.update(label=np.where((d["label"] == 2) & (d["t"] > 3.0), 1, d["label"])),
        "Contact segment too short",
    ),
    "short driving": (
        lambda d: d.update(label=np.where((d["label"] == 1) & (d["t"] < 2.497), 0, d["label"])),
        "Driving segment too short: 1 samples",
    ),
    "bad code": (_set("label", 3, 7), "unknown subtask code 7 at sample 3"),
    "empty": (lambda d: d.update({k: a[:0] for k, a in d.items()}), "no samples"),
    "2-d": (lambda d: d.update(t=d["t"][:, None]), "t must be one-dimensional"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises_a_one_line_message(case: str) -> None:
    d = _good()
    edit, phrase = BAD_INPUTS[case]
    edit(d)
    with pytest.raises(InputError) as err:
        trial_metrics(d["t"], d["v"], d["f_h"], d["f_int"], d["label"])
    assert phrase in str(err.value)
    assert "\n" not in str(err.value)


def test_band_above_nyquist_is_refused() -> None:
    d = _good()
    with pytest.raises(InputError, match="too low for the 1-300 Hz band"):
        cfg = MetricsConfig(band_hz=(1.0, 300.0))
        trial_metrics(d["t"], d["v"], d["f_h"], d["f_int"], d["label"], cfg)


# -- the CLI


def write_csv(path: Path, cols: dict[str, object], header: str | None = None) -> Path:
    names = list(cols)
    rows = zip(*[np.asarray(c) for c in cols.values()], strict=True)
    lines = [header if header is not None else ",".join(names)]
    lines += [",".join(x if isinstance(x, str) else repr(float(x)) for x in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def good_csv_columns() -> dict[str, object]:
    tr = Trial(fs_hz=500.0, driving_s=2.0, contact_s=3.0)
    drv = tr.mask(subtask.DRIVING, 0)
    v = np.where(drv, 0.04, 0.0) + np.where(
        tr.mask(subtask.CONTACT), 0.001 * np.sin(2 * np.pi * 6.0 * tr.contact_time()), 0.0
    )
    f_h = np.where(drv, 12.0, 2.0)
    names = np.array(subtask.NAMES)[tr.label]
    return {
        "t": tr.t,
        "v": v,
        "f_h": f_h,
        "f_int": 0.5 * f_h,
        "note": ["x"] * v.size,
        "label": names,
    }


def test_cli_prints_the_metrics_as_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_csv(tmp_path / "trial.csv", good_csv_columns())
    assert main(["metrics", "--input", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert tuple(out) == KEYS
    assert out["mean_f_h_driving_n"] == pytest.approx(12.0, rel=1e-12)
    assert out["mean_v_driving_mps"] == pytest.approx(0.04, rel=1e-12)
    assert out["effort_driving_j"] == pytest.approx(12.0 * 0.04 * 2.0, rel=1e-12)
    assert out["duration_driving_s"] == pytest.approx(2.0, rel=1e-12)
    assert out["duration_contact_s"] == pytest.approx(3.0, rel=1e-12)
    assert out["peak_osc_amplitude_contact_mps"] == pytest.approx(0.001, rel=0.02)
    assert out["peak_osc_frequency_contact_hz"] == pytest.approx(6.0, abs=0.05)
    assert out["peak_osc_amplitude_contact_boxcar_mps"] == pytest.approx(0.001, rel=0.04)


def test_cli_table_names_every_metric(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_csv(tmp_path / "trial.csv", good_csv_columns())
    assert main(["metrics", "--input", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == list(KEYS)
    assert lines[2].split()[1:] == ["0.96", "J"]


def test_cli_runs_as_a_program(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "trial.csv", good_csv_columns())
    res = subprocess.run(
        [sys.executable, "-m", "phrilab", "metrics", "--input", str(path), "--json"],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["effort_driving_j"] == pytest.approx(0.96, rel=1e-12)


def _bad_csv(case: str, tmp_path: Path) -> Path:
    cols = good_csv_columns()
    labels = np.asarray(cols["label"])
    p = tmp_path / "trial.csv"
    if case == "missing column":
        del cols["f_int"]
    elif case == "no driving":
        cols["label"] = np.where(labels == "driving", "idle", labels)
    elif case == "no contact":
        cols["label"] = np.where(labels == "contact", "driving", labels)
    elif case == "time":
        t = np.asarray(cols["t"], dtype=float).copy()
        t[400] = t[398]
        cols["t"] = t
    elif case == "non-numeric":
        v = np.asarray(cols["v"]).astype(object)
        v[10] = "fast"
        cols["v"] = v
    elif case == "unknown label":
        lab = labels.astype(object)
        lab[20] = "drilling"
        cols["label"] = lab
    elif case == "empty":
        p.write_text("")
        return p
    elif case == "header only":
        p.write_text("t,v,f_h,f_int,label\n")
        return p
    elif case == "short row":
        p = write_csv(p, cols)
        lines = p.read_text().splitlines()
        lines[5] = "0.5,0.0"
        p.write_text("\n".join(lines) + "\n")
        return p
    elif case == "missing file":
        return tmp_path / "nothing.csv"
    elif case == "suffix":
        return write_csv(tmp_path / "trial.txt", cols)
    return write_csv(p, cols)


BAD_FILES = {
    "missing column": "missing column(s) f_int",
    "no driving": "no Driving segment",
    "no contact": "no Contact segment",
    "time": "time is not strictly increasing at sample 400",
    "non-numeric": "line 12: column v is not a number: 'fast'",
    "unknown label": "line 22: unknown subtask label 'drilling'",
    "empty": "the file is empty",
    "header only": "no data rows",
    "short row": "line 6: no value in column f_h",
    "missing file": "no such file",
    "suffix": "unsupported trial file type '.txt'",
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_cli_bad_file_exits_2_with_one_line(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _bad_csv(case, tmp_path)
    assert main(["metrics", "--input", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("phrilab metrics: error: ")
    assert str(path) in lines[0]
    assert BAD_FILES[case] in lines[0]
