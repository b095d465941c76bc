# Does each variant of variants.py keep PointNet2's parameter gradients equal to the torch
# reference's (tests/test_pointnet.py::test_parameter_gradients_match_torch_fp64, fp64, 1e-10,
# one object per checkpointed block)? Once with XLA's optimizations on, once with the test
# suite's settings (tests/conftest.py: JAX_DISABLE_MOST_OPTIMIZATIONS=1, the older emitters),
# which are read when jax is imported, so they are set here. From the repository root.
cd "$(dirname "$0")/../../.."
for opt in on off; do
  for v in base save_dots save_small; do
    env $([ $opt = off ] && echo JAX_DISABLE_MOST_OPTIMIZATIONS=1 XLA_FLAGS=--xla_cpu_use_fusion_emitters=false) \
    PYTHONPATH=.:benchmarks/results/pointnet_save_residuals python -c "
import pytest, variants
from mambaplace_jax.nn import pointnet
variants.apply('$v', pointnet)
rc = pytest.main(['-q', '-n', '0', '-o', 'addopts=', '-p', 'no:warnings', '--no-header',
                  'tests/test_pointnet.py::test_parameter_gradients_match_torch_fp64'])
print('optimizations $opt, $v:', 'gradients equal torch' if rc == 0 else 'GRADIENTS DIFFER (pytest exit %d)' % rc)" 2>&1 | grep -E "passed|failed|gradients|GRADIENTS|Error"
  done
done
