"""How good a predicted track is, in numpy: the papers' metrics and the ones a robot mouth needs.

Papers: blendshape L2 (speaker-agnostic paper: the L2 distance between predicted and reference blendshape
vectors, averaged over frames), lip vertex error LVE (blendshape paper: per frame the largest L2
distance over the lip vertices, mm, averaged over frames), average LVE (the mean over lip
vertices instead of the max), LBE / FBE (lip / full-face blendshape error; the paper does not
define them exactly: here the mean absolute error over the mouth-and-jaw channels / all 52).

Robot: bilabial closure rate (share of /p b m/ during which the predicted lips close, aperture
≤ `CLOSED_MM` through the basis; also for /m/ and for /p b/ apart, since a voiced /m/ has no
burst to hear), pause frames with the mouth open (of the frames in the silences before, between
and after words, at least `PAUSE_MARGIN_S` from any word, the share whose predicted aperture
exceeds `PAUSE_OPEN_SHARE` of the reference's median open-vowel aperture: a mouth that babbles
in the noise between words), false-closure rate (share of the frames with the reference
lips clearly open, ≥ `OPEN_MM`, where the predicted lips are closed: the price of closing
eagerly), closure AUC (ROC AUC separating lip aperture on open vowels
from bilabials), rounding AUC (mouth width on spread vowels vs rounded /u o w/), jawOpen
Pearson r, and the lag of predicted jawOpen behind the reference by cross-correlation (ms,
positive = late), with animaface.controller.measure.xcorr_lag_s.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES
from animaface.controller.measure import xcorr_lag_s
from animaface.controller.model.basis import Basis

#: Lips this close (mm, through the basis) count as closed; the sim test uses 0.5 mm at the phone's middle.
CLOSED_MM = 1.0
#: Reference lips at least this far apart count as clearly open (for the false-closure rate).
OPEN_MM = 3.0
#: Pause frames this far (s) from any word count; nearer ones belong to the word's onset or release.
PAUSE_MARGIN_S = 0.1
#: A pause frame is open when its aperture exceeds this share of the median open-vowel aperture.
PAUSE_OPEN_SHARE = 0.3
_SILENCES = frozenset({"sil", "_", "pau", "sp", "h#", "<sil>", ""})

MOUTH_CHANNELS: tuple[str, ...] = tuple(n for n in ARKIT_NAMES if n.startswith(("jaw", "mouth")))
_MOUTH_IDX = np.array([ARKIT_INDEX[n] for n in MOUTH_CHANNELS])
_JAW = ARKIT_INDEX["jawOpen"]

# Phone classes over the toy phones (a e i o u w m b p), ARPAbet (stress digits ignored) and IPA.
_CLASSES: dict[str, frozenset[str]] = {
    "bilabial": frozenset({"p", "b", "m", "em"}),
    "open": frozenset({"a", "aa", "ae", "ah", "ao", "aw", "ay", "ɑ", "æ", "ʌ", "ɔ", "aɪ", "aʊ", "ɐ"}),
    "rounded": frozenset({"u", "o", "w", "uw", "ow", "uh", "oy", "ʊ", "oʊ", "əʊ", "ɔɪ", "uː", "oː"}),
    "spread": frozenset({"i", "e", "iy", "ih", "eh", "ey", "ɪ", "ɛ", "eɪ", "iː", "e:"}),
}


def _bare(label: str) -> str:
    return re.sub(r"[0-9ˈˌ]", "", label.strip().lower())


def phone_class(label: str) -> str | None:
    """'bilabial', 'open', 'rounded', 'spread' or None for a phone label."""
    p = _bare(label)
    for name, members in _CLASSES.items():
        if p in members:
            return name
    return None


def is_silence(label: str) -> bool:
    """True for the pause labels of every phone set the corpora use (SIL, _, pau, sp)."""
    return label.strip().lower() in _SILENCES


def pause_frames(phones: Sequence[tuple[str, float, float]], fps: float, n: int,
                 margin_s: float = PAUSE_MARGIN_S) -> np.ndarray:
    """Indices of the frames inside silences that lie at least `margin_s` from every non-silent phone."""
    t = np.arange(n) / fps
    inside = np.zeros(n, bool)
    near = np.zeros(n, bool)
    for label, start, end in phones:
        if is_silence(label):
            inside |= (t >= start) & (t < end)
        else:
            near |= (t > start - margin_s) & (t < end + margin_s)
    return np.flatnonzero(inside & ~near)


def roc_auc(positive: Sequence[float], negative: Sequence[float]) -> float:
    """P(a positive scores above a negative), ties half: the Mann–Whitney form of ROC AUC."""
    pos, neg = np.asarray(positive, float), np.asarray(negative, float)
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    diff = pos[:, None] - neg[None, :]
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or np.std(a) < 1e-9 or np.std(b) < 1e-9:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def blendshape_l2(pred: np.ndarray, ref: np.ndarray) -> float:
    """Mean over frames of the L2 norm of the 52-channel difference."""
    return float(np.linalg.norm(pred - ref, axis=1).mean())


def lip_vertex_errors(pred: np.ndarray, ref: np.ndarray, basis: Basis) -> tuple[float, float]:
    """(LVE, average LVE) in mm: per frame the max / mean lip-vertex distance, averaged over frames."""
    d = np.linalg.norm(basis.vertices(pred)[:, basis.lip] - basis.vertices(ref)[:, basis.lip], axis=-1)
    return float(d.max(axis=1).mean()), float(d.mean())


def _segments(phones: Sequence[tuple[str, float, float]], fps: float,
              n: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(class, all frames, middle-half frames) of each classified phone with at least one frame."""
    out = []
    for label, start, end in phones:
        cls = phone_class(label)
        if cls == "bilabial":
            cls = "bilabial_m" if _bare(label) in ("m", "em") else "bilabial_pb"
        if cls is None:
            continue
        frames = np.arange(int(np.ceil(start * fps)), int(np.floor(end * fps)) + 1)
        frames = frames[(frames >= 0) & (frames < n)]
        if frames.size == 0:
            continue
        q = (end - start) / 4
        mid = np.arange(int(np.ceil((start + q) * fps)), int(np.floor((end - q) * fps)) + 1)
        mid = mid[(mid >= 0) & (mid < n)]
        if mid.size == 0:
            mid = np.array([min(max(int(round((start + end) / 2 * fps)), 0), n - 1)])
        out.append((cls, frames, mid))
    return out


@dataclass
class SegmentScores:
    """Raw per-phone scores, pooled over utterances before the rates and AUCs are taken."""

    bilabial_min_mm: list[float] = field(default_factory=list)
    bilabial_labels: list[str] = field(default_factory=list)  # 'm' or 'pb', parallel to bilabial_min_mm
    bilabial_mid_mm: list[float] = field(default_factory=list)
    open_mid_mm: list[float] = field(default_factory=list)
    rounded_width_mm: list[float] = field(default_factory=list)
    spread_width_mm: list[float] = field(default_factory=list)
    pause_mm: list[float] = field(default_factory=list)  # predicted aperture on each pause frame
    ref_open_mid_mm: list[float] = field(default_factory=list)  # the reference's, open vowels' middles

    def extend(self, other: "SegmentScores") -> None:
        for k in vars(self):
            getattr(self, k).extend(getattr(other, k))

    def summary(self, closed_mm: float = CLOSED_MM) -> dict[str, float]:
        b = np.asarray(self.bilabial_min_mm)
        labels = np.asarray(self.bilabial_labels)
        m, pb = b[labels == "m"], b[labels == "pb"]
        pause = np.asarray(self.pause_mm)
        threshold = PAUSE_OPEN_SHARE * float(np.median(self.ref_open_mid_mm)) if self.ref_open_mid_mm else float("nan")
        return {
            "bilabials": int(b.size),
            "bilabial_closure_rate": _rate(b <= closed_mm),
            "m_closure_rate": _rate(m <= closed_mm),
            "pb_closure_rate": _rate(pb <= closed_mm),
            "closure_auc": roc_auc(self.open_mid_mm, self.bilabial_mid_mm),
            "rounding_auc": roc_auc(self.spread_width_mm, self.rounded_width_mm),
            "pause_frames": int(pause.size),
            "pause_open_rate": _rate(pause > threshold) if np.isfinite(threshold) else float("nan"),
        }


def _rate(hits: np.ndarray) -> float:
    return float(hits.mean()) if hits.size else float("nan")


def segment_scores(pred: np.ndarray, phones: Sequence[tuple[str, float, float]], basis: Basis,
                   fps: float, ref: np.ndarray | None = None) -> SegmentScores:
    """Aperture and mouth width of the predicted face over each bilabial, open, rounded, spread
    phone, and its aperture on the pause frames (with `ref`, the reference's open vowels too,
    which set the pause threshold)."""
    ap = basis.aperture_mm(pred)
    width = basis.mouth_width_mm(pred)
    ref_ap = basis.aperture_mm(ref) if ref is not None else None
    s = SegmentScores()
    for cls, frames, mid in _segments(phones, fps, pred.shape[0]):
        if cls.startswith("bilabial"):
            s.bilabial_labels.append("m" if cls == "bilabial_m" else "pb")
            s.bilabial_min_mm.append(float(ap[frames].min()))
            s.bilabial_mid_mm.append(float(ap[mid].mean()))
        elif cls == "open":
            s.open_mid_mm.append(float(ap[mid].mean()))
            if ref_ap is not None:
                s.ref_open_mid_mm.append(float(ref_ap[mid].mean()))
        elif cls == "rounded":
            s.rounded_width_mm.append(float(width[mid].mean()))
        else:
            s.spread_width_mm.append(float(width[mid].mean()))
    s.pause_mm.extend(float(v) for v in ap[pause_frames(phones, fps, pred.shape[0])])
    return s


def frame_metrics(pred: np.ndarray, ref: np.ndarray, basis: Basis, fps: float) -> dict[str, float]:
    """Per-utterance metrics that need only the two (T, 52) tracks."""
    lve, alve = lip_vertex_errors(pred, ref, basis)
    return {
        "bs_l2": blendshape_l2(pred, ref),
        "bs_mse": float(np.mean((pred - ref) ** 2)),
        "lve_mm": lve,
        "avg_lve_mm": alve,
        "lbe": float(np.abs(pred[:, _MOUTH_IDX] - ref[:, _MOUTH_IDX]).mean()),
        "fbe": float(np.abs(pred - ref).mean()),
        "jaw_r": pearson(pred[:, _JAW], ref[:, _JAW]),
        "aperture_r": pearson(basis.aperture_mm(pred), basis.aperture_mm(ref)),
        "lag_ms": xcorr_lag_s(ref[:, _JAW], pred[:, _JAW], fps) * 1000.0,
        "false_closure_rate": _false_closures(basis.aperture_mm(pred), basis.aperture_mm(ref)),
    }


def _false_closures(pred_gap: np.ndarray, ref_gap: np.ndarray) -> float:
    open_ = ref_gap >= OPEN_MM
    return float((pred_gap[open_] <= CLOSED_MM).mean()) if open_.any() else float("nan")


def aggregate(rows: Sequence[dict[str, float]], scores: SegmentScores,
              closed_mm: float = CLOSED_MM) -> dict[str, float]:
    """Means of the per-utterance metrics (lag: median, robust to one bad utterance) + pooled phone scores."""
    out: dict[str, float] = {"utterances": len(rows)}
    for key in ("bs_l2", "bs_mse", "lve_mm", "avg_lve_mm", "lbe", "fbe", "jaw_r", "aperture_r", "false_closure_rate"):
        vals = np.array([r[key] for r in rows], float)
        out[key] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
    lags = np.array([r["lag_ms"] for r in rows], float)
    out["lag_ms"] = float(np.nanmedian(lags)) if np.isfinite(lags).any() else float("nan")
    out.update(scores.summary(closed_mm))
    return out
