"""The README stays a front door: short, and its map, commands and links match the code."""

from __future__ import annotations

import re
from pathlib import Path

from pipeline.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_it_is_short():
    assert len(README.splitlines()) <= 200


def test_the_folder_map_is_the_code():
    """Every package of model/ and pipeline/, at any depth, is in the map, and every folder
    and file the map names exists (two spaces of indent per level; other lines continue)."""
    block = README[README.index("## Where the method lives"):]
    block = block[block.index("```") + 3:]
    block = block[:block.index("```")]
    folders, files, path = set(), set(), []
    for line in block.strip().splitlines():
        name = line.split()[0]
        if not name.endswith(("/", ".py")):
            continue  # a description running over two lines
        depth = (len(line) - len(line.lstrip())) // 2
        del path[depth:]
        if name.endswith("/"):
            path.append(name.rstrip("/"))
            folders.add("/".join(path))
        else:
            files.add("/".join([*path, name]))
    packages = {str(p.parent.relative_to(ROOT)) for top in ("model", "pipeline")
                for p in (ROOT / top).rglob("__init__.py")}
    assert folders == packages | {"model", "pipeline"}
    assert all((ROOT / f).is_file() for f in files), files


def test_commands_and_targets_exist():
    makefile = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, flags=re.M))
    named = set(re.findall(r"`make ([a-z][\w-]*)", README))
    assert named - targets == set()
    commands = set(re.findall(r"`tempens ([a-z][\w-]*)", README))
    commands |= {f"bench-{b}" for b in re.findall(r"bench-\{([\w,]+)\}", README)[0].split(",")}
    commands.discard("bench-")
    assert commands - set(COMMANDS) == set()


def test_local_links_resolve():
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target
