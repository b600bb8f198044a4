"""A numpy ``Generator`` for numba kernels without numba's per-call unboxing.

numba unboxes a ``Generator`` argument through its bit generator's ctypes interface on every call (three
``ctypes.cast`` calls and several attribute reads, several microseconds: more than the detector's whole
frame).  :func:`generator_handle` reads those addresses once; :func:`generator_from`, inside a kernel, builds
numba's ``Generator`` value from them, so the kernel draws with numba's implementations of numpy's
algorithms on the same bit generator, advancing the Python object's state as the Python methods would.

The handle holds raw addresses into the generator: whoever holds a handle must keep its generator alive.
"""

from __future__ import annotations

import ctypes

import numpy as np
from numba.core import cgutils, types
from numba.extending import intrinsic

#: the bit generator fields numba's ``Generator`` model reads, in the handle's order
_FIELDS = (
    "state_address",
    "state",
    "fnptr_next_uint64",
    "fnptr_next_uint32",
    "fnptr_next_double",
    "bit_generator",
)
_GENERATOR = types.NumPyRandomGeneratorType("NumPyRandomGeneratorType")
_BIT_GENERATOR = types.NumPyRandomBitGeneratorType("bit_generator")  # the member type of numba's model


def generator_handle(rng: np.random.Generator) -> np.ndarray:
    """(6,) uint64 addresses of ``rng``'s bit generator for :func:`generator_from` (keep ``rng`` alive)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"expected a numpy Generator, got {type(rng).__name__}")
    binding = rng.bit_generator.ctypes

    def address(function) -> int:
        return ctypes.cast(function, ctypes.c_void_p).value

    values = (
        binding.state_address,
        binding.state.value,
        address(binding.next_uint64),
        address(binding.next_uint32),
        address(binding.next_double),
        binding.bit_generator.value,
    )
    return np.array(values, dtype=np.uint64)


@intrinsic
def generator_from(typingctx, handle):
    """numba's ``Generator`` over the bit generator whose addresses ``handle`` holds (no Python object)."""
    if not (isinstance(handle, types.Array) and handle.dtype == types.uint64 and handle.ndim == 1):
        return None
    sig = _GENERATOR(handle)

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        generator = cgutils.create_struct_proxy(signature.return_type)(context, builder)
        bitgen = cgutils.create_struct_proxy(_BIT_GENERATOR)(context, builder)
        for index, name in enumerate(_FIELDS):
            value = builder.load(cgutils.gep_inbounds(builder, array.data, index))
            setattr(bitgen, name, value)
        bitgen.parent = cgutils.get_null_value(bitgen.parent.type)
        generator.bit_generator = bitgen._getvalue()
        generator.meminfo = cgutils.get_null_value(generator.meminfo.type)
        generator.parent = cgutils.get_null_value(generator.parent.type)
        return generator._getvalue()

    return sig, codegen
