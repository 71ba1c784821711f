"""Files replaced atomically, safe when several processes write the same path."""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path


def write_atomically(path: Path, write: Callable[[Path], object]) -> None:
    """Call ``write(temporary path)`` and rename the file it wrote onto ``path``.

    The temporary file, beside ``path``, has a name of this process's own (its pid and a
    random part), so processes writing the same ``path`` at once never rename each other's
    half-written file, and a reader of ``path`` sees one whole version. A failed ``write``
    leaves ``path`` as it was and no temporary file.
    """
    partial = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.partial")
    try:
        write(partial)
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
