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
    block = README[README.index("## Where the method lives"):]
    block = block[block.index("```") + 3:]
    block = block[:block.index("```")]
    mapped, top = set(), None
    for line in block.strip().splitlines():
        name = line.split()[0]
        if not line.startswith(" "):
            top = name.rstrip("/")
        else:
            mapped.add(f"{top}/{name.rstrip('/')}")
    packages = {str(p.parent.relative_to(ROOT)) for top in ("model", "pipeline")
                for p in (ROOT / top).glob("*/__init__.py")}
    assert mapped == packages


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
