"""Locating and running SUMO's command-line tools (netgenerate, netconvert, sumo).

The binaries come from the `eclipse-sumo` wheel (the optional `sumo` extra); nothing is
installed any other way. Every tool runs with a fixed environment and fixed arguments, so the
same inputs give the same outputs on every run.
"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path


class SumoUnavailableError(RuntimeError):
    """The optional SUMO extra is not installed (pip install -e .[sumo])."""


class SumoToolError(RuntimeError):
    """A SUMO tool exited with an error; the message holds the command and its stderr."""


def sumo_home() -> Path:
    """The SUMO_HOME of the installed `eclipse-sumo` wheel (bin/, data/, tools/ below it).

    Raises SumoUnavailableError when the wheel is not installed.
    """
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as err:
        raise SumoUnavailableError(
            "SUMO is not installed: pip install -e .[sumo] (eclipse-sumo, libsumo, sumolib)"
        ) from err
    home = getattr(sumo, "SUMO_HOME", None)
    if home is None or not Path(home, "bin").is_dir():
        raise SumoUnavailableError(f"the `sumo` package has no usable SUMO_HOME ({home!r})")
    return Path(home)


def binary(name: str) -> str:
    """Absolute path of the SUMO tool `name` (e.g. 'netgenerate', 'netconvert', 'sumo')."""
    import sumolib

    found = sumolib.checkBinary(name, bindir=str(sumo_home() / "bin"))
    if not Path(found).is_file():
        raise SumoUnavailableError(f"SUMO binary {name!r} not found under {sumo_home()}/bin")
    return found


def tool_environment() -> dict[str, str]:
    """Environment for SUMO tools: SUMO_HOME set (quiets XML-validation warnings), C locale."""
    env = dict(os.environ)
    env["SUMO_HOME"] = str(sumo_home())
    env["LC_ALL"] = "C"
    return env


def run_tool(name: str, args: list[str], *, cwd: Path) -> None:
    """Run SUMO tool `name` with `args` in `cwd`; raise SumoToolError with its stderr on failure."""
    command = [binary(name), *args]
    done = subprocess.run(command, cwd=cwd, env=tool_environment(), capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        raise SumoToolError(f"{' '.join(command)} failed with exit code {done.returncode}:\n"
                            f"{done.stderr.strip()[-2000:]}")


def version() -> str:
    """Version string of the installed SUMO (e.g. '1.28.0')."""
    try:
        from importlib.metadata import version as package_version

        return package_version("eclipse-sumo")
    except Exception:  # noqa: BLE001 - metadata missing: fall back to the module attribute
        import sumo

        return str(getattr(sumo, "__version__", "unknown"))
