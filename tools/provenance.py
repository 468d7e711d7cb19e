"""What the reference tools record of where a fixture came from."""

from __future__ import annotations

from pathlib import Path


def git_head(git_dir: Path) -> str:
    """The commit HEAD names in a bare git dir, read from its files (no git command)."""
    head = (git_dir / "HEAD").read_text().strip()
    if not head.startswith("ref: "):
        return head
    ref = head[5:]
    if (git_dir / ref).is_file():
        return (git_dir / ref).read_text().strip()
    for line in (git_dir / "packed-refs").read_text().splitlines():
        if line.endswith(" " + ref):
            return line.split()[0]
    raise ValueError(f"cannot resolve {ref} in {git_dir}")
