"""Test helper: walk a traced jaxpr, nested jaxprs (scan, while, cond, custom_vjp, pjit) included."""


def primitives(jaxpr):
    """(primitive name, operand dtypes, result dtype) of every equation, nested jaxprs included."""
    for eqn in jaxpr.eqns:
        yield eqn.primitive.name, tuple(str(v.aval.dtype) for v in eqn.invars), str(eqn.outvars[0].aval.dtype)
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                if hasattr(sub, "eqns"):
                    yield from primitives(sub)
                elif hasattr(getattr(sub, "jaxpr", None), "eqns"):
                    yield from primitives(sub.jaxpr)
