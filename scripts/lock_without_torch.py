"""Print a lock file (pip-compile's ``requirements/*.lock``) without the torch stack.

The locks pin PyPI's torch, whose Linux x86_64 wheel is a CUDA build that pulls several GB
of ``nvidia-*`` libraries (and triton). Where torch comes from another index
(``LAMP_TORCH_INDEX``, e.g. a CPU-only wheel index; the Dockerfile), it is installed first
from there and the rest of the lock, printed by this script, is installed with
``pip install --require-hashes --no-deps``. Standard library only (it runs before anything
is installed).

    python scripts/lock_without_torch.py requirements/serve.lock > /tmp/rest.lock
"""

from __future__ import annotations

import re
import sys

TORCH_STACK = re.compile(r"^(torch|torchvision|triton|nvidia-[a-z0-9-]+|cuda-[a-z0-9-]+)==", re.IGNORECASE)
"""Requirements that belong to the torch build, not to the project."""


def without_torch(text: str) -> str:
    out, skip = [], False
    for line in text.splitlines(keepends=True):
        if line[:1] not in (" ", "\t", "#", "\n", ""):  # a requirement starts at column 0
            skip = bool(TORCH_STACK.match(line))
        elif line[:1] == "#" or line.strip() == "":
            skip = False
        if not skip:
            out.append(line)
    return "".join(out)


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    with open(argv[0], encoding="utf-8") as f:
        sys.stdout.write(without_torch(f.read()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
