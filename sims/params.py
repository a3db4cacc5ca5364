"""A sim's tunable parameters: one typed declaration each, validated in one place."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


class ParamError(ValueError):
    """A parameter value was rejected; the message is shown to the student."""


@dataclass(frozen=True)
class Param:
    """One tunable parameter of a sim, as shown in its schema and validated on every change."""

    type: str  # "float" | "int" | "choice" | "bool"
    default: Any
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    label: str = ""
    #: free-text unit/help shown beside the control
    help: str = ""

    def schema(self) -> dict:
        out: dict[str, Any] = {"type": self.type, "default": self.default}
        if self.min is not None:
            out["min"] = self.min
        if self.max is not None:
            out["max"] = self.max
        if self.choices is not None:
            out["choices"] = list(self.choices)
        if self.label:
            out["label"] = self.label
        if self.help:
            out["help"] = self.help
        return out

    def json_schema(self) -> dict:
        """The same facts as JSON Schema (for command argument schemas)."""
        out: dict[str, Any] = {"default": self.default}
        if self.type == "choice":
            out.update(type="string", enum=list(self.choices or ()))
        else:
            out["type"] = {"float": "number", "int": "integer", "bool": "boolean"}[self.type]
        if self.min is not None:
            out["minimum"] = self.min
        if self.max is not None:
            out["maximum"] = self.max
        if self.label:
            out["title"] = self.label
        if self.help:
            out["description"] = self.help
        return out

    def validate(self, name: str, value: Any) -> Any:
        """Return the value coerced to this parameter's type, or raise ParamError."""
        if self.type == "choice":
            if not isinstance(value, str) or value not in (self.choices or ()):
                raise ParamError(f"{name} must be one of {list(self.choices or ())}, got {value!r}")
            return value
        if self.type == "bool":
            if not isinstance(value, bool):
                raise ParamError(f"{name} must be true or false, got {value!r}")
            return value
        # numbers: bool is an int in Python, but never a valid number here
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ParamError(f"{name} must be a finite number, got {value!r}")
        if self.type == "int":
            if float(value) != int(value):
                raise ParamError(f"{name} must be a whole number, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        if self.min is not None and value < self.min:
            raise ParamError(f"{name} must be ≥ {self.min}, got {value!r}")
        if self.max is not None and value > self.max:
            raise ParamError(f"{name} must be ≤ {self.max}, got {value!r}")
        return value


def validate_params(schema: dict[str, Param], params: dict[str, Any] | None,
                    extra: dict[str, Param] | None = None) -> dict[str, Any]:
    """Validate a partial parameter dict against a schema; all-or-nothing.

    ``extra`` adds names that are allowed only here (e.g. ``episodes`` for ``evaluate``).
    Raises ParamError naming the first bad entry; returns only the given keys, coerced.
    """
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise ParamError("params must be an object of name: value")
    allowed = {**schema, **(extra or {})}
    out = {}
    for name, value in params.items():
        if name not in allowed:
            raise ParamError(f"unknown parameter {name!r}; known: {sorted(allowed)}")
        out[name] = allowed[name].validate(name, value)
    return out


def defaults(schema: dict[str, Param]) -> dict[str, Any]:
    return {name: p.default for name, p in schema.items()}


def params_json_schema(schema: dict[str, Param]) -> dict:
    """A JSON Schema object whose properties are these params."""
    return {"type": "object", "additionalProperties": False,
            "properties": {k: p.json_schema() for k, p in schema.items()}}


#: Arguments every ``evaluate`` accepts besides the sim's own params.
EVAL_SEED = Param("int", 0, min=0, max=2**32 - 1, label="seed")


def _checked(name: str, param: Param, value: Any) -> Any:
    return param.validate(name, value)


def args_model(model_name: str, schema: dict[str, Param]) -> type:
    """A pydantic model of command arguments declared as Params (defaults filled, unknown
    names refused, each value checked by its Param), so a fact is stated once."""
    from functools import partial
    from typing import Annotated

    from pydantic import BeforeValidator, ConfigDict, WithJsonSchema, create_model

    fields: dict[str, Any] = {name: (Annotated[Any, BeforeValidator(partial(_checked, name, p)),
                               WithJsonSchema(p.json_schema())], p.default)
              for name, p in schema.items()}
    return create_model(model_name, __config__=ConfigDict(extra="forbid"), **fields)
