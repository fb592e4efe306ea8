#!/bin/bash
# The bytes a copy of this working tree takes (tracked files and untracked files git does not ignore)
# plus the extra paths given, against a transfer limit: exit 1 when over.
#   bash experiments/bench/gpu/carry_size.sh .whl          # LIMIT_MIB (default 64) sets the limit
# Sizes are disk usage in KiB (du's blocks), a little above the bytes sent.
cd "$(git rev-parse --show-toplevel)" || exit 2
tree=$(git ls-files -z -co --exclude-standard | xargs -0 -r du -k 2>/dev/null | awk '{s += $1} END {print s + 0}')
carry=0
for p in "$@"; do
  [ -e "$p" ] || { echo "path $p does not exist" >&2; exit 2; }
  carry=$(( carry + $(du -sk "$p" | cut -f1) ))
done
limit=$(( ${LIMIT_MIB:-64} * 1024 )); total=$(( tree + carry ))
printf 'tree %d MiB + extra %d MiB = %d MiB of %d MiB\n' $(( tree / 1024 )) $(( carry / 1024 )) $(( total / 1024 )) $(( limit / 1024 ))
[ "$total" -le "$limit" ] || { echo "over the limit: leave out wheels the code never imports, or carry less" >&2; exit 1; }
