"""PyTorch checkpoint -> NNX conversion (strict, table-driven). See `torch_state` for the rules."""

from .torch_state import (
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
