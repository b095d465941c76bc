# keep_means.patch (pointnet._KEEP: the per-object means kept for the backward) against main
# before it (f9111a4, in a git worktree): PointNet2 train fwd+bwd over 16 cells, compact layout,
# benchmarks/pointnet.py's measure; one process per run, alternated four times. Run from the
# repository root with the patch applied to the working tree (`git apply keep_means.patch`);
# keep_means.log was recorded that way.
cd "$(dirname "$0")/../../.."
base=/tmp/pointnet_keep_base
[ -d $base ] || git worktree add -q --detach $base f9111a4
echo "load $(cat /proc/loadavg)"
for r in 1 2 3 4; do
  for tree in $base .; do
    label=$([ $tree = . ] && echo keep_means || echo main)
    (cd $tree && PYTHONPATH=. python -c "
from benchmarks.pointnet import measure
print('$label', end=' ')
measure(16, 3, ['train_fwd_bwd'], ['compact'])" 2>&1 | grep -v Warn)
  done
done
echo "load $(cat /proc/loadavg)"
