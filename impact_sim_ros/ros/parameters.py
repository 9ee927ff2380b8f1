"""
Declaring and validating a node's ROS parameters from one table.

Each node lists its parameters as ``ParameterSpec`` rows: the name, the default, the unit, the
paper's symbol and the rule. ``declare`` turns them into ``ParameterDescriptor`` s with
``FloatingPointRange`` s where a range applies, and ``validate_change`` is the body of an
on-set callback: it rejects a wrong type, non-finite numbers and values outside a rule with a
reason that names the parameter and the rule, and leaves names the node does not own to other
callbacks.

Types. The descriptors allow dynamic typing so that a value of the wrong type reaches
``validate_change``, whose reason names the parameter (rclpy's own type check says only
"Wrong parameter type, expected 'Type.DOUBLE' got 'Type.INTEGER'", which in an atomic update
of several parameters does not tell which one). The type is still fixed: ``declare`` and
``validate_change`` accept only the type of the default, so ``ros2 param set /controller Kp 20``
(an integer) is refused with "Kp must be of type float, got integer"; write 20.0.
"""

import math
import re
import sys
from typing import Callable, Dict, Iterable, List, NamedTuple, Optional

from impact_sim_ros.contract import MAX_DELAY_TICKS
from impact_sim_ros.errors import ParameterError
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

DELAY_RULE = f'0..{MAX_DELAY_TICKS}'
_RULES = {
    '> 0': (lambda value: value > 0.0, 0.0),
    '>= 0': (lambda value: value >= 0.0, 0.0),
    'finite': (lambda value: True, None),
    # A SCHED_FIFO priority (0: normal scheduling).
    '0..99': (lambda value: 0 <= value <= 99, 0),
    # A TCP port (0: any free port).
    '0..65535': (lambda value: 0 <= value <= 65535, 0),
    # The lockstep plant's delay [ticks] (contract.MAX_DELAY_TICKS).
    DELAY_RULE: (lambda value: 0 <= value <= MAX_DELAY_TICKS, 0),
}
# The rules that are a closed range of whole numbers: rule -> (lowest, highest).
_INTEGER_RANGES = {'0..99': (0, 99), '0..65535': (0, 65535), DELAY_RULE: (0, MAX_DELAY_TICKS)}


class ParameterSpec(NamedTuple):
    """One parameter: ``rule`` is '> 0', '>= 0', 'finite', a range of ``_RULES`` or None."""

    name: str
    default: object
    description: str
    unit: str = ''
    symbol: str = ''
    rule: Optional[str] = 'finite'
    read_only: bool = False
    choices: tuple = ()


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """Return the ParameterDescriptor of ``spec``: description with unit, symbol and range."""
    text = spec.description
    if spec.symbol:
        text += f' ({spec.symbol} in the paper)'
    if spec.unit:
        text += f' [{spec.unit}]'
    if spec.rule in ('> 0', '>= 0'):
        text += f'; must be {spec.rule}'
    elif spec.rule in _INTEGER_RANGES:
        text += '; {} to {}'.format(*_INTEGER_RANGES[spec.rule])
    if spec.choices:
        text += f'; one of {", ".join(spec.choices)}'
    # dynamic_typing: the type is checked by declare and validate_change (module docstring).
    result = ParameterDescriptor(description=text, read_only=spec.read_only,
                                 dynamic_typing=True)
    if spec.rule in _RULES and isinstance(spec.default, float):
        lower = _RULES[spec.rule][1]
        if lower is not None:
            # FloatingPointRange is inclusive, so '> 0' is finished by validate_change.
            result.floating_point_range = [FloatingPointRange(
                from_value=lower, to_value=sys.float_info.max, step=0.0)]
    elif spec.rule in ('> 0', '>= 0') and isinstance(spec.default, int):
        result.integer_range = [IntegerRange(
            from_value=1 if spec.rule == '> 0' else 0, to_value=2 ** 62, step=0)]
    elif spec.rule in _INTEGER_RANGES:
        lowest, highest = _INTEGER_RANGES[spec.rule]
        result.integer_range = [IntegerRange(from_value=lowest, to_value=highest, step=1)]
    return result


def declare(node: Node, specs: Iterable[ParameterSpec]) -> Dict[str, object]:
    """
    Declare ``specs`` on ``node`` and return their values.

    Raises
    ------
    ValueError
        With one line naming the parameter, when a value given at start-up (a params file,
        ``-p``) has the wrong type or breaks its rule.

    """
    values = {}
    for spec in specs:
        try:
            parameter = node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except InvalidParameterTypeException as error:
            raise ParameterError(f'parameter {spec.name}: {error}'.splitlines()[0]) from None
        except InvalidParameterValueException as error:
            # rclpy's range check: restate it as the rule, with the value it quotes.
            quoted = re.search(r'value \(([^)]*)\)', str(error))
            if quoted and (spec.rule in ('> 0', '>= 0') or spec.rule in _INTEGER_RANGES):
                rule = _rule_text(spec.rule)
                raise ParameterError(f'{spec.name} = {quoted.group(1)} must be {rule}') from None
            raise ParameterError(f'parameter {spec.name}: {error}'.splitlines()[0]) from None
        expected = _parameter_type(spec.default)
        if parameter.type_ != expected:
            hint = ' (write 1.0, not 1)' if expected == Parameter.Type.DOUBLE else ''
            raise ParameterError(f'parameter {spec.name}: must be of type '
                                 f'{type(spec.default).__name__}{hint}, got '
                                 f'{_type_name(parameter.type_)} {parameter.value!r}')
        values[spec.name] = parameter.value
        reason = check_value(spec, parameter.value)
        if reason:
            raise ParameterError(reason)
    return values


def check_value(spec: ParameterSpec, value) -> Optional[str]:
    """Return why ``value`` is not acceptable for ``spec``, or None."""
    if spec.choices and value not in spec.choices:
        return f'{spec.name} = {value!r} must be one of {", ".join(spec.choices)}'
    if spec.rule is None or isinstance(value, (str, bool)):
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return f'{spec.name} = {value!r} must be finite'
    test, _ = _RULES[spec.rule]
    if not test(value):
        return f'{spec.name} = {value!r} must be {_rule_text(spec.rule)}'
    return None


def _rule_text(rule: str) -> str:
    return f'in {rule}' if rule in _INTEGER_RANGES else rule


def validate_change(parameters: List[Parameter], specs: Dict[str, ParameterSpec],
                    check_whole: Optional[Callable[[Dict[str, object]], Optional[str]]] = None,
                    current: Optional[Callable[[str], object]] = None,
                    describe: Optional[Callable[[str], ParameterDescriptor]] = None
                    ) -> SetParametersResult:
    """
    Validate a change: the body of an on-set-parameters callback for ``specs``.

    Each owned parameter is checked against its type and rule; then ``check_whole`` gets the
    owned values after the change (``current`` supplies the unchanged ones) and may reject the
    combination, e.g. a plant that fails its own validation. ``describe`` (the node's
    ``describe_parameter``) lets the stored descriptors keep the declared type: with dynamic
    typing rclpy writes the new value's type into them before the callbacks run, also for a
    change that is then rejected.
    """
    owned = [parameter for parameter in parameters if parameter.name in specs]
    result = _validate(owned, specs, check_whole, current)
    if describe is not None:
        for parameter in owned:
            describe(parameter.name).type = _parameter_type(specs[parameter.name].default).value
    return result


def _validate(owned, specs, check_whole, current) -> SetParametersResult:
    for parameter in owned:
        spec = specs[parameter.name]
        if parameter.type_ == Parameter.Type.NOT_SET:
            return SetParametersResult(successful=False,
                                       reason=f'{parameter.name} cannot be undeclared')
        expected = _parameter_type(spec.default)
        if parameter.type_ != expected:
            return SetParametersResult(
                successful=False,
                reason=f'{parameter.name} must be of type {type(spec.default).__name__}, '
                       f'got {_type_name(parameter.type_)}')
        reason = check_value(spec, parameter.value)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
    if owned and check_whole is not None and current is not None:
        values = {name: current(name) for name in specs}
        values.update({parameter.name: parameter.value for parameter in owned})
        reason = check_whole(values)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
    return SetParametersResult(successful=True)


def _parameter_type(default) -> Parameter.Type:
    # The type rclpy infers from the default, as a statically typed declaration would fix it.
    return Parameter.Type.from_parameter_value(default)


def _type_name(type_: Parameter.Type) -> str:
    return type_.name.lower().replace('_', ' ')


class DeclaredTypes:
    """
    Node mixin: a parameter's descriptor always reports the type it was declared with.

    With dynamic typing rclpy writes a new value's type into the stored descriptor before it
    validates the change, and leaves it there when it rejects the whole call before the on-set
    callbacks run (a read-only parameter in the same call), so ``ros2 param describe`` would
    then show the type of a value that was never set. ``parameter_specs`` names the node's own.
    """

    parameter_specs: Dict[str, ParameterSpec] = {}

    def describe_parameter(self, name: str) -> ParameterDescriptor:
        descriptor = super().describe_parameter(name)
        spec = self.parameter_specs.get(name)
        if spec is not None:
            descriptor.type = _parameter_type(spec.default).value
        return descriptor
