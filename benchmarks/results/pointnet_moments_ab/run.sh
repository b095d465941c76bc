# PointNet2 train fwd+bwd over 16 cells (benchmarks/pointnet.py's batch), three ways of taking the
# per-object moments of _object_moments (variants.py); run from the repository root.
cd "$(dirname "$0")/../../.."
echo "load $(cat /proc/loadavg)"
for v in base einsum where; do
  PYTHONPATH=.:benchmarks/results/pointnet_moments_ab python benchmarks/results/pointnet_moments_ab/pn_ab.py $v 16 2>&1 | grep -v Warn
done
echo "load $(cat /proc/loadavg)"
