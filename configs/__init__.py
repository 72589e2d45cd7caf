"""Named experiment presets; each module exposes get_config() -> dtpp_jax.config.Config.

`load` resolves the model's 'auto' settings (compute dtype, kernel set) for this machine
(dtpp_jax.model.kernels.auto), so the config it returns, and the one saved beside a
checkpoint, names what actually ran.
"""
import importlib
import importlib.util
from pathlib import Path

PRESETS = ("paper", "reference", "cpu", "tiny")


def load(name_or_path: str):
    """Config from a preset name ('cpu') or a file path ('configs/cpu.py'), with
    model.compute_dtype and model.kernels 'auto' resolved on this host."""
    from dtpp_jax.model.kernels import resolve_config

    return resolve_config(_get_config(name_or_path))


def _get_config(name_or_path: str):
    if name_or_path in PRESETS:
        return importlib.import_module(f"configs.{name_or_path}").get_config()
    path = Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"config {name_or_path!r}: not a preset ({', '.join(PRESETS)}) "
                                f"and no such file")
    spec = importlib.util.spec_from_file_location(f"_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise AttributeError(f"config file {path} defines no get_config()")
    return module.get_config()
