"""PyTorch checkpoint -> NNX conversion: the `mambaplace convert-text2loc` command (`text2loc`) and
the strict, table-driven state-dict reader it and `text.t5` share (`nn.torch_state`, re-exported)."""

from mambaplace_jax.nn.torch_state import (
    CONV,
    TRANSPOSE,
    ConversionError,
    Match,
    TorchParam,
    Transform,
    load_torch_state,
    match_torch_state,
    state_dict_from_file,
    torch_param_table,
    torch_state_dict,
)

__all__ = [
    "CONV",
    "TRANSPOSE",
    "ConversionError",
    "Match",
    "TorchParam",
    "Transform",
    "load_torch_state",
    "match_torch_state",
    "state_dict_from_file",
    "torch_param_table",
    "torch_state_dict",
]
