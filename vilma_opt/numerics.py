"""placeholder until the numerics branch lands"""
from collections.abc import Callable

ProgressFn = Callable[[float, float], None]
