"""The base of every config section: unknown keys rejected, frozen, finite values, no booleans
for numbers."""

from __future__ import annotations

from typing import Any, get_args

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator


def _wants_number(annotation: Any) -> bool:
    """True when ``annotation`` holds int or float (alone or inside a tuple) and never bool."""
    if annotation is bool:
        return False
    if annotation in (int, float):
        return True
    args = [a for a in get_args(annotation) if a is not Ellipsis]
    return bool(args) and all(a is not bool for a in args) and any(map(_wants_number, args))


def _holds_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, (list, tuple)) and any(map(_holds_bool, value))


class _Section(BaseModel):
    # NaN or infinity passes every bound check (gt=0 holds for inf, comparisons fail for NaN)
    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_number(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic's lax mode reads true as 1 and false as 0: `outer_iterations=true` would run
        # once. Strict types would also refuse ints for floats and TOML lists for tuples, so only
        # booleans are refused here, for every int or float field (and tuples of them).
        field = cls.model_fields.get(info.field_name or "")
        if field is not None and _wants_number(field.annotation) and _holds_bool(value):
            raise ValueError("expected a number, not a boolean (true or false)")
        return value
