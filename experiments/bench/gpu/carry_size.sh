#!/bin/bash
# Before a `run` call: the bytes the device tool sends (tracked and untracked-not-ignored files plus the
# carried paths) against its 64 MiB limit; exit 1 when over. Usage: bash experiments/carry_size.sh .whl
# The thirteenth session's last call was refused for size (33 MB of tracked results + the 32 MB .whl/).
# mujoco-studio, mujoco-studio-wasm and pyopengl (14 MB) are never imported by this library's code path
# (checked on CPU with an import blocker: a swimmer + halfcheetah sweep ran), so move them out of .whl/:
#   mkdir -p .whl-unused && mv .whl/mujoco_studio* .whl/pyopengl* .whl-unused/   (.gitignore lists /.whl-unused/)
cd "$(git rev-parse --show-toplevel)" || exit 2
# Sizes are disk usage in KiB (du's blocks, not bytes): 66 MB of bytes (62.9 MiB) was refused, 65.2 MiB of blocks.
tree=$(git ls-files -z -co --exclude-standard | xargs -0 -r du -k 2>/dev/null | awk '{s += $1} END {print s + 0}')  # (xargs may split: no du -c total)
carry=0; for p in "$@"; do [ -e "$p" ] || { echo "carry path $p does not exist" >&2; exit 2; }; carry=$(( carry + $(du -sk "$p" | cut -f1) )); done
limit=$(( 64 * 1024 )); total=$(( tree + carry ))
printf 'tree %d MiB + carry %d MiB = %d MiB of %d MiB (disk usage)\n' $(( tree / 1024 )) $(( carry / 1024 )) $(( total / 1024 )) $(( limit / 1024 ))
[ "$total" -le "$limit" ] || { echo "over the device's 64 MiB limit: slim .whl/ (above) or carry less" >&2; exit 1; }
