# The same as run.sh, base against save_small only, four times (a second run).
ROUNDS="1 2 3 4" VARIANTS="base save_small" bash "$(dirname "$0")/run.sh"
