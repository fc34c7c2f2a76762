"""The files a swarm writes into its output directory, and how: each JSON file atomically (a temporary file
beside it, then a rename), so a reader never sees half a file."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

#: The recording; ``RECORDING + ".partial"`` until the session is complete.
RECORDING = "session.mcap"
DETECTIONS_JSON = "detections.json"
REPORT_JSON = "report.json"
#: Written once every process is started: endpoints and process ids of the running swarm.
RUNTIME_JSON = "swarm.json"


def write_json(path: Path, document: Any) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as file:
            json.dump(document, file, indent=1)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
