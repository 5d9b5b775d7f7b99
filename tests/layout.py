"""The layout the four scripts share (issue 21): the algorithm above one fence line, the infrastructure below it."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]
FENCE = "# ====================== infrastructure: a learner may skip everything below this line ======================\n"
# Below the fence, each script's own part: the resumable fields, the int fields that may be 0, and validate_args.
OWN_START, OWN_END = "RESUMABLE_CHANGES = (", "\ndef _flag("


def split(text: str) -> tuple:
    """(the algorithm: everything above the fence, the infrastructure: the fence and everything below it)."""
    assert text.count(FENCE) == 1, "exactly one fence line"
    i = text.index(FENCE)
    return text[:i], text[i:]


def shared_infrastructure(text: str) -> str:
    """The part below the fence that every script shares: all of it but the script's own part."""
    below = split(text)[1]
    i, j = below.index(OWN_START), below.index(OWN_END)
    return below[:i] + below[j:]
