"""Server paths out of anything a client reads (job errors, messages, problem details)."""

from __future__ import annotations

import re

# An absolute file system path of two or more components ("/data/artefacts/ab/x.tif"),
# not inside a relative path or a word ("lowres/highres", "nm/px"), and not one of the
# API's own URL paths (which are public).
_SERVER_PATH = re.compile(r"(?<![\w.~/-])(?!/api/)(?:/[\w.+@~-]+){2,}/?")


def redact_paths(text: str | None) -> str | None:
    """``text`` with every absolute server path replaced by its last component.

    The guard for messages that reach clients: the name of the file stays, where it
    lives on the server does not. Applied when a job error is stored (``app.queue``)
    and again when errors and messages are served.
    """
    if not text:
        return text
    return _SERVER_PATH.sub(lambda m: m.group(0).rstrip("/").rsplit("/", 1)[-1], text)
