"""The maps of the code stay true to the tree: docs/architecture.md "Rooms" lists every
module (and nothing else), README "What is where" names every package folder and only
files that exist."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("plants", "fmus", "controller", "can_bridge", "harness")


def _block(path: Path, heading: str) -> list[str]:
    text = path.read_text()
    section = text[text.index(heading):]
    body = section.split("```", 2)[1]
    return body.splitlines()[1:]


def tree_modules() -> set[str]:
    return {p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
            if p.name != "__init__.py" and "__pycache__" not in p.parts}


def tree_folders() -> set[str]:
    return {p.parent.relative_to(ROOT).as_posix() + "/" for pkg in PACKAGES
            for p in (ROOT / pkg).rglob("__init__.py")}


def rooms() -> set[str]:
    out, folder = set(), None
    for line in _block(ROOT / "docs" / "architecture.md", "## Rooms"):
        if re.match(r"^[\w/]+/$", line.strip()) and not line.startswith(" "):
            folder = line.strip()
        elif m := re.match(r"^  ([\w.]+\.py)\s", line):
            out.add(folder + m.group(1))
    return out


def test_the_rooms_are_every_module():
    listed, tree = rooms(), tree_modules()
    assert sorted(tree - listed) == [], "modules missing from docs/architecture.md Rooms"
    assert sorted(listed - tree) == [], "docs/architecture.md Rooms names modules that do not exist"


def test_what_is_where_names_every_folder_and_only_real_files():
    lines = _block(ROOT / "README.md", "## What is where")
    folders, folder, named = set(), None, []
    for line in lines:
        m = re.match(r"^([\w/]+/)\s", line)
        if m:
            folder = m.group(1)
            folders.add(folder)
        named += [(folder, f) for f in re.findall(r"\b([\w]+\.py)\b", line)]
    assert sorted(tree_folders() - folders) == [], "package folders missing from README What is where"
    missing = [f"{d}{f}" for d, f in named if not (ROOT / d / f).is_file()]
    assert missing == [], "README What is where names files that do not exist"
