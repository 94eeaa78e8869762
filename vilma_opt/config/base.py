"""The base of every config section: unknown keys rejected, frozen, finite values."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Section(BaseModel):
    # NaN or infinity passes every bound check (gt=0 holds for inf, comparisons fail for NaN)
    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )
