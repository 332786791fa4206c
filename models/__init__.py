"""Arm models shipped with armctl: one folder per arm, ``<arm>/<arm>.xml`` + ``<arm>/arm.toml``."""

from importlib.resources import files
from pathlib import Path


def arm_dir(name: str) -> Path:
    """Folder of a shipped arm model [path]; raises ``KeyError`` listing the known arms."""
    root = files(__name__)
    path = Path(str(root / name))
    if not (path / "arm.toml").is_file():
        raise KeyError(f"unknown arm {name!r}; known arms: {', '.join(available()) or 'none'}")
    return path


def available() -> list[str]:
    """Names of the shipped arms, sorted."""
    root = Path(str(files(__name__)))
    return sorted(p.name for p in root.iterdir() if (p / "arm.toml").is_file())


def scene_path(name_or_path: str | Path) -> Path:
    """A scene's MJCF: a shipped scene's name (``models/scenes/<name>.xml``) or the path of any MJCF file;
    raises ``FileNotFoundError`` naming the shipped scenes."""
    p = Path(name_or_path)
    if p.suffix == ".xml" or len(p.parts) > 1:
        if not p.is_file():
            raise FileNotFoundError(f"scene file {p} does not exist")
        return p
    shipped = Path(str(files(__name__))) / "scenes" / f"{p.name}.xml"
    if not shipped.is_file():
        raise FileNotFoundError(f"unknown scene {str(name_or_path)!r}; shipped scenes: {', '.join(scenes()) or 'none'} "
                                "(or give the path of an MJCF file)")
    return shipped


def scenes() -> list[str]:
    """Names of the shipped scenes, sorted."""
    root = Path(str(files(__name__))) / "scenes"
    return sorted(p.stem for p in root.glob("*.xml")) if root.is_dir() else []
