"""The paper's per-trial performance metrics (Sec. 4.2), as pure functions of one trial's samples.

Over one trial with samples t (s), v (m/s), F_h (N), F_int (N) and subtask labels:

- Driving is [t_d, t_c): t_d is the first Driving sample, t_c the first Contact sample after it.
  Every sample in between counts, whatever its label (an Idle flicker inside Driving stays in).
- Contact is the first Contact run: from t_c up to the first later sample not labelled Contact,
  or to the end of the trial. The retract that follows drilling is left out: it is a large slow
  motion that would otherwise dominate the 1-2 Hz bins.
- F_h^ave = (1/(t_c - t_d)) int F_h dt and v_ave likewise, E_h^tot = int |F_h v| dt over Driving,
  with each sample held until the next one (the rectangle rule a sampled loop implies, exact for
  piecewise-constant signals; so t_c - t_d is exactly the Driving duration).
- A_f^max: the Contact velocity, linearly detrended, band-passed (Butterworth, zero phase), then
  Hann-windowed and zero-padded into a single-sided amplitude spectrum normalised so that a
  steady sinusoid of amplitude A reads A; the peak within the band and its frequency. Beside
  it the same peak with a plain FFT (boxcar), and over steady drilling (Contact without its
  first 0.5 s, where touching the surface rings).
  See docs/metrics.md for every choice and the accuracy measured.

    from analysis.metrics import trial_metrics
    m = trial_metrics(t_s, v_mps, f_h_n, f_int_n, label)   # label: controller.subtask codes
    m.to_dict()

Needs numpy and scipy only.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Final, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft, signal

from controller import subtask
from controller.errors import InputError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TrialMetrics:
    """The paper's metrics for one trial (Sec. 4.2); NaN never appears."""

    mean_f_h_driving_n: float  # F_h^ave, mean human force over Driving, N
    mean_v_driving_mps: float  # v_ave, mean velocity over Driving, m/s
    effort_driving_j: float  # E_h^tot = int |F_h v| dt over Driving, J
    peak_osc_amplitude_contact_mps: float  # A_f^max, peak of the 1-20 Hz velocity spectrum, m/s
    peak_osc_frequency_contact_hz: float  # frequency of that peak, Hz
    duration_driving_s: float  # t_c - t_d, s
    duration_contact_s: float  # length of the first Contact run, s
    peak_osc_amplitude_contact_boxcar_mps: float  # A_f^max with a plain FFT (no window), m/s
    peak_osc_amplitude_steady_mps: float  # A_f^max over Contact after its onset transient, m/s

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


METRIC_KEYS: Final = tuple(f.name for f in fields(TrialMetrics))

METRIC_UNITS: Final = {
    "mean_f_h_driving_n": "N",
    "mean_v_driving_mps": "m/s",
    "effort_driving_j": "J",
    "peak_osc_amplitude_contact_mps": "m/s",
    "peak_osc_frequency_contact_hz": "Hz",
    "duration_driving_s": "s",
    "duration_contact_s": "s",
    "peak_osc_amplitude_contact_boxcar_mps": "m/s",
    "peak_osc_amplitude_steady_mps": "m/s",
}

METRIC_MEANINGS: Final = {
    "mean_f_h_driving_n": "F_h^ave: mean human force over Driving [t_d, t_c), signed",
    "mean_v_driving_mps": "v_ave: mean end-effector velocity over Driving, signed",
    "effort_driving_j": "E_h^tot: human effort, integral of |F_h v| dt over Driving",
    "peak_osc_amplitude_contact_mps": (
        "A_f^max: peak of the single-sided amplitude spectrum of the 1-20 Hz band-passed "
        "Contact velocity (Hann window)"
    ),
    "peak_osc_frequency_contact_hz": "frequency of the oscillation peak",
    "duration_driving_s": "t_c - t_d: length of Driving",
    "duration_contact_s": "length of the first Contact run, up to the target depth",
    "peak_osc_amplitude_contact_boxcar_mps": (
        "A_f^max with a plain FFT (boxcar window, the paper's wording) over the whole Contact run"
    ),
    "peak_osc_amplitude_steady_mps": (
        "A_f^max of steady drilling: the Contact run without its first 0.5 s (the onset "
        "transient), the configured window"
    ),
}
"""One line per metric key for data dictionaries (docs/metrics.md has the full definitions)."""

Window = Literal["hann", "boxcar"]


@dataclass(frozen=True, slots=True)
class MetricsConfig:
    """How the metrics are computed; the defaults are the documented paper settings.

    band_hz: pass band of the oscillation filter and of the peak search, Hz (paper: 1-20).
    filter_order: Butterworth prototype order N (the band-pass has order 2N; filtering forward
        and backward squares its magnitude response).
    detrend: remove the least-squares line from the Contact velocity before filtering.
    window: "hann" (default; amplitude normalised by the window sum) or "boxcar" (plain FFT).
    pad_factor: zero-pad the FFT to at least this many times the segment length.
    min_contact_s: shortest Contact run accepted, s (one period of the band's lower edge).
    min_driving_samples: fewest Driving samples accepted.
    steady_skip_s: the onset transient the steady-drilling peak leaves out, s (at most half
        the Contact run, and never below the spectrum's 16 samples).
    """

    band_hz: tuple[float, float] = (1.0, 20.0)
    filter_order: int = 4
    detrend: bool = True
    window: Window = "hann"
    pad_factor: int = 8
    min_contact_s: float = 1.0
    min_driving_samples: int = 2
    steady_skip_s: float = 0.5

    def __post_init__(self) -> None:
        lo, hi = self.band_hz
        if not 0.0 < lo < hi:
            raise InputError(f"band_hz must satisfy 0 < low < high, got {self.band_hz}")
        if self.filter_order < 1:
            raise InputError(f"filter_order must be at least 1, got {self.filter_order}")
        if self.window not in ("hann", "boxcar"):
            raise InputError(f"window must be 'hann' or 'boxcar', got {self.window!r}")
        if self.pad_factor < 1:
            raise InputError(f"pad_factor must be at least 1, got {self.pad_factor}")
        if self.min_contact_s < 0.0:
            raise InputError(f"min_contact_s must be >= 0, got {self.min_contact_s}")
        if self.min_driving_samples < 1:
            raise InputError(f"min_driving_samples must be >= 1, got {self.min_driving_samples}")
        if not self.steady_skip_s >= 0.0:
            raise InputError(f"steady_skip_s must be >= 0, got {self.steady_skip_s}")


PAPER: Final = MetricsConfig()

# Fewest Contact samples the filter and the FFT can work with, whatever min_contact_s says.
_MIN_CONTACT_SAMPLES: Final = 16


@dataclass(frozen=True, slots=True)
class Segments:
    """Sample indices of the Driving and Contact segments of one trial.

    Driving is samples [driving_start, contact_start), Contact is [contact_start, contact_stop).
    """

    driving_start: int
    contact_start: int
    contact_stop: int


# ---------------------------------------------------------------------------------------------
# Oscillation spectrum (vectorised along the last axis)


def oscillation_spectrum(
    v_mps: ArrayLike, fs_hz: float, config: MetricsConfig = PAPER
) -> tuple[FloatArray, FloatArray]:
    """Single-sided amplitude spectrum of band-passed velocity.

    v_mps: shape (..., n), uniformly sampled at fs_hz; each row is one segment.
    Returns (f_hz of shape (m,), amplitude_mps of shape (..., m)); a steady sinusoid of
    amplitude A at f inside the band reads A |H(f)|^2, |H| the Butterworth band-pass gain.
    """
    x = np.asarray(v_mps, dtype=np.float64)
    n = x.shape[-1]
    lo, hi = config.band_hz
    if hi >= fs_hz / 2.0:
        raise InputError(
            f"sampling rate {fs_hz:g} Hz is too low for the {lo:g}-{hi:g} Hz band "
            f"(needs more than {2 * hi:g} Hz)"
        )
    if n < _MIN_CONTACT_SAMPLES:
        raise InputError(f"segment too short for the spectrum: {n} samples")
    if config.detrend:
        x = signal.detrend(x, axis=-1, type="linear")
    sos = signal.butter(config.filter_order, [lo, hi], btype="bandpass", fs=fs_hz, output="sos")
    # Even reflection over one period of the low edge keeps the edge transient below A.
    padlen = min(n - 1, round(fs_hz / lo))
    y = signal.sosfiltfilt(sos, x, axis=-1, padtype="even", padlen=padlen)
    w = signal.get_window("hann", n, fftbins=False) if config.window == "hann" else np.ones(n)
    n_fft = fft.next_fast_len(config.pad_factor * n, real=True)
    spectrum = np.abs(fft.rfft(y * w, n=n_fft, axis=-1)) / w.sum()
    spectrum[..., 1:] *= 2.0  # single-sided: fold the negative frequencies into every bin but DC
    if n_fft % 2 == 0:
        spectrum[..., -1] /= 2.0  # Nyquist bin has no mirror image
    return fft.rfftfreq(n_fft, d=1.0 / fs_hz), spectrum


def peak_oscillation(
    v_mps: ArrayLike, fs_hz: float, config: MetricsConfig = PAPER
) -> tuple[FloatArray, FloatArray]:
    """Peak amplitude (m/s) and its frequency (Hz) of the band-passed velocity within the band.

    v_mps: shape (..., n). Returns two arrays of shape (...) (0-d for one segment).
    """
    f_hz, amp = oscillation_spectrum(v_mps, fs_hz, config)
    lo, hi = config.band_hz
    in_band = np.flatnonzero((f_hz >= lo) & (f_hz <= hi))
    k = in_band[np.argmax(amp[..., in_band], axis=-1)]
    return np.take_along_axis(amp, k[..., None], axis=-1)[..., 0], f_hz[k]


# ---------------------------------------------------------------------------------------------
# One trial


def _column(name: str, x: ArrayLike) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise InputError(f"{name} must be one-dimensional, got shape {a.shape}")
    return a


def _labels(label: ArrayLike) -> NDArray[np.int64]:
    raw = np.asarray(label)
    if raw.ndim != 1:
        raise InputError(f"label must be one-dimensional, got shape {raw.shape}")
    codes = raw.astype(np.int64, copy=False) if raw.dtype.kind in "iub" else None
    if codes is None:
        f = raw.astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(f) | (f != np.round(f)))
        if bad.size:
            raise InputError(f"label is not an integer code at sample {bad[0]}: {raw[bad[0]]!r}")
        codes = f.astype(np.int64)
    known = np.isin(codes, (subtask.UNKNOWN, subtask.IDLE, subtask.DRIVING, subtask.CONTACT))
    if not known.all():
        i = int(np.flatnonzero(~known)[0])
        raise InputError(f"label has unknown subtask code {codes[i]} at sample {i}")
    return codes


def find_segments(label: ArrayLike) -> Segments:
    """Driving and Contact segments from a label sequence (controller.subtask codes)."""
    codes = _labels(label)
    driving = np.flatnonzero(codes == subtask.DRIVING)
    if driving.size == 0:
        raise InputError("no Driving segment: no sample is labelled driving")
    i_d = int(driving[0])
    contact = np.flatnonzero(codes[i_d:] == subtask.CONTACT)
    if contact.size == 0:
        raise InputError(
            f"no Contact segment: no sample is labelled contact after Driving (sample {i_d})"
        )
    i_c = i_d + int(contact[0])
    left = np.flatnonzero(codes[i_c:] != subtask.CONTACT)
    i_e = i_c + int(left[0]) if left.size else codes.size
    return Segments(driving_start=i_d, contact_start=i_c, contact_stop=i_e)


def trial_metrics(
    t_s: ArrayLike,
    v_mps: ArrayLike,
    f_h_n: ArrayLike,
    f_int_n: ArrayLike,
    label: ArrayLike,
    config: MetricsConfig = PAPER,
) -> TrialMetrics:
    """The paper's metrics (Sec. 4.2) for one trial.

    t_s: sample times, s, strictly increasing, shape (n,); v_mps: end-effector velocity along
    the drilling axis, m/s; f_h_n: human force F_h, N; f_int_n: interaction force F_int, N
    (checked, not used by these metrics); label: subtask codes (controller.subtask), shape (n,).
    Raises InputError naming the problem for bad input.
    """
    cols = {
        "t": _column("t", t_s),
        "v": _column("v", v_mps),
        "f_h": _column("f_h", f_h_n),
        "f_int": _column("f_int", f_int_n),
    }
    codes = _labels(label)
    lengths = {name: a.size for name, a in cols.items()} | {"label": codes.size}
    if len(set(lengths.values())) != 1:
        described = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise InputError(f"lengths differ: {described} samples")
    t = cols["t"]
    if t.size == 0:
        raise InputError("the trial has no samples")
    for name, a in cols.items():
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise InputError(f"{name} is not finite (NaN or inf) at sample {bad[0]}")
    dt = np.diff(t)
    if (dt <= 0.0).any():
        i = int(np.flatnonzero(dt <= 0.0)[0]) + 1
        raise InputError(
            f"time is not strictly increasing at sample {i} (t={t[i]:.6g} s after {t[i - 1]:.6g} s)"
        )
    seg = find_segments(codes)
    v, f_h = cols["v"], cols["f_h"]

    # Each sample holds until the next one; the last sample holds for one more period.
    hold_s = np.append(dt, dt[-1] if dt.size else 0.0)
    drv = slice(seg.driving_start, seg.contact_start)
    n_drv = seg.contact_start - seg.driving_start
    if n_drv < config.min_driving_samples:
        raise InputError(
            f"Driving segment too short: {n_drv} samples "
            f"(need at least {config.min_driving_samples})"
        )
    w = hold_s[drv]
    duration_driving_s = float(t[seg.contact_start] - t[seg.driving_start])

    con = slice(seg.contact_start, seg.contact_stop)
    n_con = seg.contact_stop - seg.contact_start
    duration_contact_s = float(hold_s[con].sum())
    if duration_contact_s < config.min_contact_s or n_con < _MIN_CONTACT_SAMPLES:
        raise InputError(
            f"Contact segment too short: {duration_contact_s:.3g} s, {n_con} samples "
            f"(need at least {config.min_contact_s:g} s and {_MIN_CONTACT_SAMPLES} samples)"
        )
    v_con, fs_hz = uniform_contact(t, v, seg)
    amp, f_pk = peak_oscillation(v_con, fs_hz, config)
    amp_boxcar, _ = peak_oscillation(v_con, fs_hz, replace(config, window="boxcar"))
    skip = max(
        0, min(round(config.steady_skip_s * fs_hz), n_con // 2, n_con - _MIN_CONTACT_SAMPLES)
    )
    amp_steady, _ = peak_oscillation(v_con[skip:], fs_hz, config)

    return TrialMetrics(
        mean_f_h_driving_n=float(np.dot(f_h[drv], w) / w.sum()),
        mean_v_driving_mps=float(np.dot(v[drv], w) / w.sum()),
        effort_driving_j=float(np.dot(np.abs(f_h[drv] * v[drv]), w)),
        peak_osc_amplitude_contact_mps=float(amp),
        peak_osc_frequency_contact_hz=float(f_pk),
        duration_driving_s=duration_driving_s,
        duration_contact_s=duration_contact_s,
        peak_osc_amplitude_contact_boxcar_mps=float(amp_boxcar),
        peak_osc_amplitude_steady_mps=float(amp_steady),
    )


def uniform_contact(t_s: FloatArray, v_mps: FloatArray, seg: Segments) -> tuple[FloatArray, float]:
    """The Contact run's velocity (m/s) resampled onto its mean-rate grid, and that rate (Hz).

    The FFT needs uniform samples: for uniformly sampled data this is the identity; it absorbs
    loop jitter otherwise (t_s is the controller's clock, not a nominal one).
    """
    con = slice(seg.contact_start, seg.contact_stop)
    t_con = t_s[con]
    n_con = t_con.size
    fs_hz = float((n_con - 1) / (t_con[-1] - t_con[0]))
    grid = t_con[0] + np.arange(n_con) / fs_hz
    return np.interp(grid, t_con, v_mps[con]), fs_hz


def metrics_columns(metrics: Iterable[TrialMetrics]) -> dict[str, FloatArray]:
    """Trial metrics as one array per key (for the statistics), in the order given."""
    rows = [m.to_dict() for m in metrics]
    return {k: np.array([r[k] for r in rows], dtype=np.float64) for k in METRIC_KEYS}


# ---------------------------------------------------------------------------------------------
# Trial input files


@dataclass(frozen=True, slots=True)
class TrialSignals:
    """The signals the metrics need, one value per sample (shapes (n,))."""

    t_s: FloatArray
    v_mps: FloatArray
    f_h_n: FloatArray
    f_int_n: FloatArray
    label: NDArray[np.int64]  # controller.subtask codes


CSV_COLUMNS: Final = ("t", "v", "f_h", "f_int", "label")


def read_trial_csv(path: Path) -> TrialSignals:
    """A trial from CSV: header row with columns t (s), v (m/s), f_h (N), f_int (N), label
    (idle / driving / contact); other columns are ignored."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in reader.fieldnames or ()]
            if not header:
                raise InputError(f"{path}: the file is empty")
            missing = [c for c in CSV_COLUMNS if c not in header]
            if missing and {"trial_id", "t_s", "v_mps"} <= set(header):
                raise _ExportSamples()
            if missing:
                raise InputError(
                    f"{path}: missing column(s) {', '.join(missing)} (have {', '.join(header)})"
                )
            reader.fieldnames = header
            values: dict[str, list[float]] = {c: [] for c in CSV_COLUMNS[:-1]}
            labels: list[int] = []
            for row in reader:
                line = reader.line_num
                for c in CSV_COLUMNS[:-1]:
                    values[c].append(_number(path, line, c, row.get(c)))
                labels.append(_label_code(path, line, row.get("label")))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a trial file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file") from None
    except csv.Error as exc:
        raise InputError(f"{path}: malformed CSV: {exc}") from None
    if not labels:
        raise InputError(f"{path}: no data rows after the header")
    return TrialSignals(
        t_s=np.array(values["t"]),
        v_mps=np.array(values["v"]),
        f_h_n=np.array(values["f_h"]),
        f_int_n=np.array(values["f_int"]),
        label=np.array(labels, dtype=np.int64),
    )


class _ExportSamples(Exception):
    """The CSV is an export's samples table, not a one-trial CSV."""


def _number(path: Path, line: int, column: str, text: str | None) -> float:
    if text is None:
        raise InputError(f"{path}, line {line}: no value in column {column}")
    try:
        return float(text)
    except ValueError:
        raise InputError(
            f"{path}, line {line}: column {column} is not a number: {text!r}"
        ) from None


def _label_code(path: Path, line: int, text: str | None) -> int:
    if text is None:
        raise InputError(f"{path}, line {line}: no value in column label")
    try:
        return subtask.code(text)
    except ValueError as exc:
        raise InputError(f"{path}, line {line}: {exc}") from None


def signals_from_records(rec: np.ndarray) -> TrialSignals:
    """The analysed part of a trial's records (controller.wire.RECORD_DTYPE): from the start
    to the target depth (RETRACT), as the paper's recordings end there, with the ground-truth
    labels when the trial has them (the simulation), else the processed labels."""
    from controller.wire import target_index

    end = target_index(rec["phase"])
    if end is not None:
        rec = rec[:end]
    label = rec["truth"] if (rec["truth"] >= 0).any() else rec["label"]
    return TrialSignals(
        t_s=rec["t_s"].astype(float),
        v_mps=rec["v_mps"].astype(float),
        f_h_n=rec["f_h_n"].astype(float),
        f_int_n=rec["f_int_n"].astype(float),
        label=label.astype(np.int64),
    )


def read_trial_file(path: Path) -> TrialSignals:
    """A phrilab trial file (`.phtrial`), see signals_from_records."""
    from controller.trialfile import read_trial

    return signals_from_records(read_trial(path).records)


def signals_metrics(s: TrialSignals, config: MetricsConfig | None = None) -> TrialMetrics:
    return trial_metrics(s.t_s, s.v_mps, s.f_h_n, s.f_int_n, s.label, config or PAPER)


def read_exported_trial(path: Path, trial: int | None = None) -> TrialSignals:
    """One trial of a `phrilab export` (its samples.csv or samples.parquet, or the folder),
    segmented as the trial table does (analysis.trials.analysed_signals): the best onset
    labels of the export when it has them, else the records' own labels."""
    from analysis.studysource import exported_trial
    from analysis.trials import analysed_signals

    records, onsets, chosen = exported_trial(path, trial)
    try:
        return analysed_signals(records, onsets)[0]
    except InputError as exc:
        raise InputError(f"{path}: trial {chosen}: {exc}") from None


def _read_csv(path: Path) -> TrialSignals:
    try:
        return read_trial_csv(path)
    except _ExportSamples:
        return read_exported_trial(path)


READERS: Final[dict[str, Callable[[Path], TrialSignals]]] = {
    ".csv": _read_csv,
    ".parquet": read_exported_trial,
    ".phtrial": read_trial_file,
}


def read_signals(path: str | Path, trial: int | None = None) -> TrialSignals:
    """A trial's signals from a file, by suffix (see READERS); an export's samples file or
    folder may hold many trials: `trial` picks one (its trial_id)."""
    p = Path(path)
    if trial is not None or p.is_dir():
        return read_exported_trial(p, trial)
    reader = READERS.get(p.suffix.lower())
    if reader is None:
        raise InputError(
            f"{p}: unsupported trial file type {p.suffix or '(no suffix)'!r} "
            f"(supported: {', '.join(sorted(READERS))}, or an export folder)"
        )
    return reader(p)


def file_metrics(
    path: str | Path, config: MetricsConfig = PAPER, trial: int | None = None
) -> TrialMetrics:
    """The paper's metrics for one trial file (or one trial of an export)."""
    s = read_signals(path, trial)
    try:
        return signals_metrics(s, config)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
