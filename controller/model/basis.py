"""Blendshape bases in millimetres: neutral vertices + one displacement field per ARKit channel.

The blendshape paper turns predicted blendshapes into mesh vertices (its transform module) so that
its loss and its lip vertex error are measured in millimetres of lip. We have no scanned face,
so this ships a procedural lip-and-jaw basis laid out like the MuJoCo face (sim/face.xml: metres
there, millimetres here; x to the subject's left, y backwards, z up; the jaw opens by rotating
about the sim's jaw hinge, 24° at jawOpen = 1 as in the sim profile). Users with a real rig can
load theirs from an .npz or a folder of OBJ files.

A basis also names three landmarks the evaluation needs: the lip vertices (LVE is over those),
the inner-lip pair whose vertical gap is the lip aperture (0 = lips just touch, as in the sim),
and the two mouth corners (their distance is the mouth width, small when the lips round).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES, canonical_name
from animaface.controller.errors import AnimafaceError

JAW_PIVOT_MM = np.array([0.0, 10.0, -34.0])
JAW_OPEN_DEG = 24.0


@dataclass(frozen=True, eq=False)
class Basis:
    """V(w) = neutral + Σ_c w_c · deltas[c], over the 52 ARKit channels in canonical order."""

    neutral: np.ndarray  # (N, 3) mm
    deltas: np.ndarray  # (52, N, 3) mm per unit weight
    lip: np.ndarray  # indices of lip vertices
    aperture_pair: tuple[int, int]  # (upper inner lip, lower inner lip)
    corner_pair: tuple[int, int]  # (left corner, right corner)

    def __post_init__(self) -> None:
        n = self.neutral.shape[0]
        if self.neutral.shape != (n, 3) or self.deltas.shape != (len(ARKIT_NAMES), n, 3):
            raise AnimafaceError(f"basis shapes do not fit: neutral {self.neutral.shape}, deltas {self.deltas.shape}")
        idx = np.concatenate([np.asarray(self.lip).ravel(), self.aperture_pair, self.corner_pair])
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise AnimafaceError(f"basis landmarks refer to vertices outside 0..{n - 1}")

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def vertices(self, weights: np.ndarray) -> np.ndarray:
        """(T, 52) weights → (T, N, 3) vertex positions in mm."""
        w = np.asarray(weights, np.float64)
        flat = self.deltas.reshape(len(ARKIT_NAMES), -1)
        return (self.neutral.reshape(1, -1) + w @ flat).reshape(w.shape[0], self.n_vertices, 3)

    def _points(self, weights: np.ndarray, idx: Sequence[int]) -> np.ndarray:
        """(T, len(idx), 3): only those vertices (the evaluation asks for two at a time, per frame)."""
        w = np.asarray(weights, np.float64)
        i = list(idx)
        return self.neutral[i][None] + np.einsum("tk,knd->tnd", w, self.deltas[:, i])

    def aperture_mm(self, weights: np.ndarray) -> np.ndarray:
        """(T,) signed lip gap: positive open, 0 touching, negative pressed together."""
        v = self._points(weights, self.aperture_pair)
        return v[:, 0, 2] - v[:, 1, 2]

    def mouth_width_mm(self, weights: np.ndarray) -> np.ndarray:
        """(T,) corner-to-corner distance: narrows when the lips round."""
        v = self._points(weights, self.corner_pair)
        return np.linalg.norm(v[:, 0] - v[:, 1], axis=-1)


def _rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def procedural_basis() -> Basis:
    """The shipped lip-and-jaw basis (55 vertices), matching the sim face's layout and jaw hinge."""
    s = np.linspace(-1, 1, 11)[1:-1]  # 9 points across each lip contour, corners apart
    half, mid_z = 30.0, -58.0
    bulge = 1 - s ** 2
    contours = {
        "upper_outer": np.stack([half * s, -88 + 8 * s ** 2, mid_z + 8 * bulge], 1),
        "upper_inner": np.stack([half * s, -86 + 6 * s ** 2, mid_z + 0 * s], 1),
        "lower_inner": np.stack([half * s, -86 + 6 * s ** 2, mid_z + 0 * s], 1),
        "lower_outer": np.stack([half * s, -87 + 7 * s ** 2, mid_z - 9 * bulge], 1),
    }
    corners = np.array([[half + 2, -79, mid_z], [-half - 2, -79, mid_z]])
    chin = np.array([[x, -84 + abs(x) * 0.3, -88 - 4 * (1 - abs(x) / 20)] for x in (-20, -10, 0, 10, 20)])
    jaw_line = np.array([[45, -40, -80], [-45, -40, -80], [38, -60, -84], [-38, -60, -84]])
    cheeks = np.array([[45, -66, -20], [52, -55, -30], [40, -70, -35],
                       [-45, -66, -20], [-52, -55, -30], [-40, -70, -35]])
    nose = np.array([[8, -91, -13], [-8, -91, -13]])
    parts = [contours["upper_outer"], contours["upper_inner"], contours["lower_inner"], contours["lower_outer"],
             corners, chin, jaw_line, cheeks, nose]
    neutral = np.concatenate(parts).astype(np.float64)
    n = neutral.shape[0]
    off = np.cumsum([0] + [len(p) for p in parts])
    uo, ui, li, lo = (np.arange(off[i], off[i + 1]) for i in range(4))
    cl, cr = off[4], off[4] + 1
    chin_i = np.arange(off[5], off[6])
    jaw_i = np.arange(off[6], off[7])
    cheek_l, cheek_r = np.arange(off[7], off[7] + 3), np.arange(off[7] + 3, off[8])
    nose_l, nose_r = off[8], off[8] + 1
    upper, lower = np.concatenate([uo, ui]), np.concatenate([li, lo])
    lips = np.concatenate([uo, ui, li, lo, [cl, cr]])

    # lateral position of every lip vertex: -1 right corner … +1 left corner
    side = np.zeros(n)
    side[lips] = np.concatenate([s, s, s, s, [1.0, -1.0]])
    left_w = np.clip(side, 0, 1) ** 1.5  # corner-centred shapes fall off towards the middle
    right_w = np.clip(-side, 0, 1) ** 1.5
    left_half = np.clip((1 + side) / 2, 0, 1)  # lip-half shapes cover the middle half-way
    right_half = np.clip((1 - side) / 2, 0, 1)
    centre = 1 - np.abs(side)

    d = {name: np.zeros((n, 3)) for name in ARKIT_NAMES}

    rot = _rot_x(JAW_OPEN_DEG)
    jaw_delta = (neutral - JAW_PIVOT_MM) @ rot.T + JAW_PIVOT_MM - neutral
    jaw_weight = np.zeros(n)
    jaw_weight[np.concatenate([lower, chin_i, jaw_i])] = 1.0
    jaw_weight[[cl, cr]] = 0.5
    d["jawOpen"] = jaw_delta * jaw_weight[:, None]
    close_weight = np.zeros(n)
    close_weight[lower] = 1.0
    close_weight[[cl, cr]] = 0.5
    d["mouthClose"] = -jaw_delta * close_weight[:, None]  # with jawOpen = mouthClose the lips meet
    jaw_moving = jaw_weight > 0
    d["jawForward"][jaw_moving, 1] = -6.0 * jaw_weight[jaw_moving]
    d["jawLeft"][jaw_moving, 0] = 6.0 * jaw_weight[jaw_moving]
    d["jawRight"][jaw_moving, 0] = -6.0 * jaw_weight[jaw_moving]

    sign = np.sign(side)
    d["mouthFunnel"][lips, 1] = -6.0 * (0.4 + 0.6 * centre[lips])
    d["mouthFunnel"][uo, 2], d["mouthFunnel"][lo, 2] = 3.0 * centre[uo], -3.0 * centre[lo]
    d["mouthFunnel"][ui, 2], d["mouthFunnel"][li, 2] = 4.0 * centre[ui], -4.0 * centre[li]
    d["mouthFunnel"][lips, 0] = -5.0 * sign[lips] * np.abs(side[lips])
    d["mouthPucker"][lips, 1] = -10.0 * (0.5 + 0.5 * centre[lips])
    d["mouthPucker"][lips, 0] = -12.0 * sign[lips] * np.abs(side[lips])
    d["mouthLeft"][lips, 0] = 8.0
    d["mouthRight"][lips, 0] = -8.0
    for suffix, w, out in (("Left", left_w, 1.0), ("Right", right_w, -1.0)):
        d["mouthSmile" + suffix][:, 2] = 7.0 * w
        d["mouthSmile" + suffix][:, 0] = out * 5.0 * w
        d["mouthSmile" + suffix][:, 1] = 3.0 * w
        d["mouthFrown" + suffix][:, 2] = -6.0 * w
        d["mouthDimple" + suffix][:, 1] = 4.0 * w
        d["mouthDimple" + suffix][:, 0] = out * 2.0 * w
        d["mouthStretch" + suffix][:, 0] = out * 8.0 * w
        d["mouthStretch" + suffix][:, 2] = -2.0 * w
    d["mouthRollLower"][lo] = [0, 3, 4]
    d["mouthRollLower"][li] = [0, 3, 1]
    d["mouthRollUpper"][uo] = [0, 3, -4]
    d["mouthRollUpper"][ui] = [0, 3, -1]
    d["mouthShrugLower"][lower] = [0, -2, 4]
    d["mouthShrugLower"][chin_i] = [0, 0, 2]
    d["mouthShrugUpper"][upper] = [0, -1, 3]
    for suffix, w in (("Left", left_half), ("Right", right_half)):
        press = d["mouthPress" + suffix]
        press[ui, 2], press[li, 2] = -1.5 * w[ui], 1.5 * w[li]
        press[uo, 2], press[lo, 2] = -1.0 * w[uo], 1.0 * w[lo]
        d["mouthLowerDown" + suffix][lower, 2] = -7.0 * w[lower]
        d["mouthUpperUp" + suffix][upper, 2] = 6.0 * w[upper]
    d["cheekPuff"][cheek_l] = [6, -3, 0]
    d["cheekPuff"][cheek_r] = [-6, -3, 0]
    d["cheekPuff"][cl], d["cheekPuff"][cr] = [2, 0, 0], [-2, 0, 0]
    d["cheekSquintLeft"][cheek_l, 2] = 4.0
    d["cheekSquintRight"][cheek_r, 2] = 4.0
    d["noseSneerLeft"][nose_l, 2], d["noseSneerRight"][nose_r, 2] = 3.0, 3.0
    d["noseSneerLeft"][upper, 2] = 1.5 * left_half[upper]
    d["noseSneerRight"][upper, 2] = 1.5 * right_half[upper]
    deltas = np.stack([d[name] for name in ARKIT_NAMES])
    return Basis(neutral, deltas, lips, (int(ui[4]), int(li[4])), (int(cl), int(cr)))


def _names_to_deltas(names: list[str], deltas: np.ndarray, n: int, where: str) -> np.ndarray:
    out = np.zeros((len(ARKIT_NAMES), n, 3))
    for name, delta in zip(names, deltas):
        canon = canonical_name(name)
        if canon is None:
            raise AnimafaceError(f"{where}: {name!r} is not an ARKit blendshape name")
        out[ARKIT_INDEX[canon]] = delta
    return out


def _landmarks(doc: dict[str, np.ndarray], n: int, where: str) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    lip = np.asarray(doc["lip"], int).ravel() if "lip" in doc else np.arange(n)
    try:
        ap = tuple(int(i) for i in np.asarray(doc["aperture_pair"]).ravel()[:2])
        co = tuple(int(i) for i in np.asarray(doc["corner_pair"]).ravel()[:2])
    except KeyError as err:
        raise AnimafaceError(f"{where}: needs {err.args[0]} (two vertex indices)") from None
    return lip, ap, co  # type: ignore[return-value]


def _read_obj(path: Path) -> np.ndarray:
    verts = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("v "):
            parts = line.split()
            try:
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            except (IndexError, ValueError):
                raise AnimafaceError(f"{path}: bad vertex line {line.strip()!r}") from None
    if not verts:
        raise AnimafaceError(f"{path}: no vertices ('v x y z' lines)")
    return np.array(verts)


def load_basis(path: str | Path, scale_to_mm: float = 1.0) -> Basis:
    """A user basis: an .npz (neutral (N,3), deltas (K,N,3), names (K,), aperture_pair, corner_pair,
    optional lip indices) or a folder of OBJs (neutral.obj + one <arkitName>.obj per shape, same
    topology, plus landmarks.txt with lines `aperture_pair i j`, `corner_pair i j`, `lip i j …`).
    Coordinates are multiplied by `scale_to_mm` (1000 for metres)."""
    p = Path(path)
    if p.is_dir():
        neutral_path = p / "neutral.obj"
        if not neutral_path.is_file():
            raise AnimafaceError(f"{p}: an OBJ basis folder needs neutral.obj")
        neutral = _read_obj(neutral_path)
        names, deltas = [], []
        for obj in sorted(p.glob("*.obj")):
            if obj.name == "neutral.obj":
                continue
            shape = _read_obj(obj)
            if shape.shape != neutral.shape:
                raise AnimafaceError(f"{obj}: {shape.shape[0]} vertices, neutral.obj has {neutral.shape[0]}")
            names.append(obj.stem)
            deltas.append(shape - neutral)
        marks_path = p / "landmarks.txt"
        if not marks_path.is_file():
            raise AnimafaceError(f"{p}: needs landmarks.txt (aperture_pair i j / corner_pair i j / lip …)")
        doc = {}
        for line in marks_path.read_text(encoding="utf-8").splitlines():
            parts = line.split()
            if parts and not parts[0].startswith("#"):
                doc[parts[0]] = np.array([int(v) for v in parts[1:]])
        where = str(p)
        delta_arr = _names_to_deltas(names, np.array(deltas).reshape(len(names), -1, 3), neutral.shape[0], where)
    elif p.suffix == ".npz" and p.is_file():
        with np.load(p, allow_pickle=False) as z:
            doc = {k: z[k] for k in z.files}
        for key in ("neutral", "deltas", "names"):
            if key not in doc:
                raise AnimafaceError(f"{p}: the basis .npz needs '{key}'")
        neutral = np.asarray(doc["neutral"], np.float64)
        where = str(p)
        delta_arr = _names_to_deltas([str(x) for x in doc["names"]], np.asarray(doc["deltas"]), neutral.shape[0], where)
    else:
        raise AnimafaceError(f"{p}: give a basis .npz file or a folder of OBJ files")
    lip, ap, co = _landmarks(doc, neutral.shape[0], where)
    return Basis(neutral * scale_to_mm, delta_arr * scale_to_mm, lip, ap, co)


def save_basis(basis: Basis, path: str | Path) -> None:
    """Write `basis` as the .npz that `load_basis` reads."""
    np.savez(path, neutral=basis.neutral, deltas=basis.deltas, names=np.array(ARKIT_NAMES), lip=basis.lip,
             aperture_pair=np.array(basis.aperture_pair), corner_pair=np.array(basis.corner_pair))


def basis_from_spec(spec: str | None) -> Basis:
    """None → the procedural basis; otherwise a path for load_basis."""
    return procedural_basis() if spec is None else load_basis(spec)
