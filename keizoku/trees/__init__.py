"""Mission trees, as data: ``*.yaml`` files (schema ``mission.schema.json``) or Python files with a
``build_tree(context)`` function. A mission is loaded by name (a file here, without its suffix)
or by a path to a tree file anywhere; ``keizoku trees`` lists the ones here.
"""

from __future__ import annotations

from pathlib import Path

TREES_DIR = Path(__file__).resolve().parent
SCHEMA_PATH = TREES_DIR / "mission.schema.json"
SUFFIXES = (".yaml", ".yml", ".py")


def mission_files() -> dict[str, Path]:
    """Mission name -> file, for every tree in this directory (not ``_*`` files)."""
    out: dict[str, Path] = {}
    for p in sorted(TREES_DIR.iterdir()):
        if p.suffix in SUFFIXES and not p.name.startswith("_") and p.name != "__init__.py":
            out.setdefault(p.stem, p)
    return out


def mission_names() -> list[str]:
    return sorted(mission_files())


def find_mission(name_or_path: str | Path) -> Path:
    """The tree file for a mission name or a path; ``ValueError`` (one line) if there is none."""
    text = str(name_or_path)
    p = Path(text).expanduser()
    if p.suffix in SUFFIXES or "/" in text or p.exists():
        if p.is_file():
            return p.resolve()
        raise ValueError(f"no tree file {text}")
    files = mission_files()
    if text in files:
        return files[text]
    raise ValueError(f"unknown mission {text!r}; known: {', '.join(files) or 'none'} "
                     "(or give the path to a .yaml or .py tree)")
