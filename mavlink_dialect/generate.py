"""Regenerate the Skein MAVLink bindings from ``skein.xml`` with pymavlink's mavgen.

Run ``python -m mavlink_dialect.generate`` after every change to ``skein.xml`` and commit the result.
``mavlink_dialect/generated/skein.py`` is mavgen output: never edit it by hand, the tests regenerate it
and fail on any difference.

Always MAVLink 2 (the 24-bit private message ids 53000+ do not fit MAVLink 1) with XSD validation on.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

from pymavlink.generator import mavgen, mavparse

DIALECT_XML = Path(__file__).resolve().parent / "skein.xml"
GENERATED_PY = Path(__file__).resolve().parent / "generated" / "skein.py"


def _run_mavgen(language: str, output: Path, xml: Path) -> None:
    opts = mavgen.Opts(
        str(output), wire_protocol=mavparse.PROTOCOL_2_0, language=language, validate=True, strict_units=False
    )
    log = io.StringIO()
    # mavgen chats on stdout and reports some errors only there (or via exit()), so capture it for the error.
    try:
        with contextlib.redirect_stdout(log):
            ok = mavgen.mavgen(opts, [str(xml)])
    except SystemExit as exc:
        raise RuntimeError(f"mavgen failed ({exc}):\n{log.getvalue()}") from exc
    if not ok:
        raise RuntimeError(f"mavgen failed:\n{log.getvalue()}")


def generate_python(out_path: Path, xml: Path = DIALECT_XML) -> None:
    """Write the Python module for ``xml`` to ``out_path``.

    The file name matters: mavgen derives the module's ``DIALECT`` constant from it, so use ``skein.py``.
    """
    out_path.parent.mkdir(parents=True, exist_ok=True)
    _run_mavgen("Python3", out_path, xml)


def generate_c(out_dir: Path, xml: Path = DIALECT_XML) -> None:
    """Write the C headers for ``xml`` under ``out_dir`` (include ``out_dir/skein/mavlink.h``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    _run_mavgen("C", out_dir, xml)


def main() -> None:
    generate_python(GENERATED_PY)
    print(f"wrote {GENERATED_PY}")


if __name__ == "__main__":
    main()
