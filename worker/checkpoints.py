"""A fit checkpoint that cannot be used is set aside, and the fit starts again.

Before this, a corrupted ``checkpoint.pt`` (a truncated write on a full disk, a bit flip)
or one written by other code made every attempt fail the same way, and a retry too. Now
the fit job checks its checkpoint before resuming (:func:`unusable_reason`) and, when it
cannot be read, or when the fit refuses it as written for another configuration,
:func:`set_aside` renames it to ``checkpoint.pt.unreadable-<UTC time>`` (kept for a
person to look at, removed with the job folder when the job ends), logs it and notes it
in ``set-aside.json`` of the job folder. :func:`set_aside_warnings` turns those notes into
the model's warnings (``checkpoint_set_aside``, source ``fit``), in every later attempt
of the job too.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

log = logging.getLogger("stereotwin.worker")

NOTES = "set-aside.json"


def _short(exc: BaseException, folder: Path) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    text = text.replace(str(folder.resolve()), "").replace(str(folder), "")[:200]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def unusable_reason(path: Path) -> str | None:
    """Why the checkpoint at ``path`` cannot be resumed from, or None (usable or absent).

    It must load with ``torch.load(weights_only=True)`` and carry the hull fit's format tag;
    whether it matches the job's configuration is the fit's own check.
    """
    path = Path(path)
    if not path.exists():
        return None
    import torch

    from stereotwin.hull.fit import CHECKPOINT_FORMAT

    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to read it means: do not resume
        return f"it could not be read ({_short(exc, path.parent)})"
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        return "it is not a hull-fit checkpoint"
    return None


def set_aside(path: Path, reason: str) -> str:
    """Rename the checkpoint out of the way, note why; return its new file name."""
    path = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.unreadable-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.unreadable-{stamp}-{n}")
    os.replace(path, target)
    notes_path = path.parent / NOTES
    try:
        notes = json.loads(notes_path.read_text())
    except (OSError, ValueError):
        notes = []
    notes.append({"file": target.name, "reason": reason, "set_aside_utc": stamp})
    tmp = notes_path.with_name(f".{NOTES}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(notes))
    os.replace(tmp, notes_path)
    log.warning("fit checkpoint set aside as %s: %s; the fit starts again from step 0", target.name, reason)
    return target.name


def set_aside_warnings(folder: Path) -> list[dict]:
    """The model warnings for the checkpoints set aside in the job folder ``folder``."""
    try:
        notes = json.loads((Path(folder) / NOTES).read_text())
    except (OSError, ValueError):
        return []
    return [{"code": "checkpoint_set_aside", "source": "fit", "file": n["file"],
             "message": f"the fit's checkpoint could not be used ({n['reason']}); it was set aside as "
                        f"{n['file']} and the fit started again from step 0"} for n in notes]
