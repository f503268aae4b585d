"""The calibration journal: every measured pose of ``aracmm calibrate``, one JSON line each,
fsynced before the next pose moves, so that an interrupted run resumes and measures only what
is missing; a journal of another plan, probe or arm model is refused (:func:`plan_digest`)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from aracmm.calibration.plan import TOUCHES_PER_POSE
from aracmm.errors import AracmmError

if TYPE_CHECKING:
    from aracmm.procedures.calibrate import CalibrateSettings, CalibrationPlanned

F64 = NDArray[np.float64]


def _digest(*texts: str) -> str:
    h = hashlib.sha256()
    for t in texts:
        h.update(t.encode("utf-8"))
    return h.hexdigest()[:16]


def plan_digest(s: CalibrateSettings, planned: CalibrationPlanned) -> str:
    """What a journal must match to be resumed: the artefacts, the poses and the probe."""
    art = json.dumps([[a.name, a.center_mm, a.diameter_mm] for a in s.plan.artefacts])
    poses = json.dumps(
        [[p.kind, p.artefact, p.branch, np.round(p.rotation, 9).tolist()] for p in planned.poses]
    )
    return _digest(art, poses, f"{s.tip_radius_mm:.9f}")


class CalibrationJournal:
    """The measured poses, one JSON line each, fsynced before the next pose moves."""

    def __init__(self, path: Path, digest: str) -> None:
        self.path = path
        self.digest = digest
        self.records: dict[int, dict[str, Any]] = {}
        if path.exists():
            self._read()
        else:
            self._append({"kind": "aracmm-calibration-journal", "version": 1, "plan": digest})

    def _read(self) -> None:
        try:
            lines = self.path.read_text(encoding="utf-8").splitlines()
            head = json.loads(lines[0]) if lines else {}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise AracmmError(f"{self.path}: not a calibration journal ({exc})") from None
        if head.get("kind") != "aracmm-calibration-journal":
            raise AracmmError(f"{self.path}: not a calibration journal")
        if head.get("plan") != self.digest:
            raise AracmmError(
                f"{self.path}: this journal belongs to another plan, probe or arm model;"
                " give another --journal or remove it"
            )
        for n, line in enumerate(lines[1:], start=2):
            try:
                rec = json.loads(line)
                i = int(rec["pose"])
                q = np.radians(np.asarray(rec["q_deg"], dtype=float))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                if n == len(lines):  # a last line cut short by an interruption
                    break
                raise AracmmError(f"{self.path}:{n}: damaged record") from None
            if q.shape != (TOUCHES_PER_POSE, 6) or not np.all(np.isfinite(q)):
                raise AracmmError(f"{self.path}:{n}: damaged record (joints)")
            try:  # journals before the joints' play was identified have none: unknown
                dirs = np.asarray(rec.get("dirs", np.zeros((TOUCHES_PER_POSE, 6))), dtype=float)
            except (TypeError, ValueError):
                dirs = np.full(1, np.nan)
            if dirs.shape != q.shape or not np.all(np.isin(dirs, (-1.0, 0.0, 1.0))):
                raise AracmmError(f"{self.path}:{n}: damaged record (directions)")
            try:  # journals before the touches' brackets were kept have none: not known
                raw = rec.get("bracket_mm", [None] * TOUCHES_PER_POSE)
                brk = np.array([np.nan if b is None else float(b) for b in raw])
            except (TypeError, ValueError):
                brk = np.full(1, np.nan)
            if brk.shape != (TOUCHES_PER_POSE,) or np.any(brk[np.isfinite(brk)] < 0):
                raise AracmmError(f"{self.path}:{n}: damaged record (brackets)")
            self.records[i] = {
                "q": q,
                "dirs": dirs,
                "bracket_mm": brk,
                "elapsed_s": float(rec.get("elapsed_s", 0.0)),
            }

    def _append(self, obj: dict[str, Any]) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(obj) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def add(
        self,
        pose: int,
        q: F64,
        elapsed_s: float,
        dirs: F64 | None = None,
        bracket_mm: F64 | None = None,
    ) -> None:
        """Pose ``pose``'s touches: joints ``q`` (rad), the joints' directions, each
        contact's bracket (mm, NaN not known: written as null)."""
        d = np.zeros_like(q) if dirs is None else np.asarray(dirs, dtype=float)
        b = np.full(q.shape[0], np.nan) if bracket_mm is None else np.asarray(bracket_mm, float)
        self._append(
            {
                "pose": pose,
                "q_deg": np.degrees(q).tolist(),
                "dirs": d.astype(int).tolist(),
                "bracket_mm": [round(float(x), 6) if np.isfinite(x) else None for x in b],
                "elapsed_s": round(elapsed_s, 3),
            }
        )
        self.records[pose] = {"q": q, "dirs": d, "bracket_mm": b, "elapsed_s": elapsed_s}
