import pytest

from antiflock_agents.errors import ConfigError
from antiflock_agents.params import Params


def test_paper_values():
    p = Params()
    assert (p.area_w, p.cell, p.v, p.T, p.Rc, p.Rs) == (2000, 25, 18, 0.2, 400, 150)
    assert (p.k_o, p.k_c, p.k_s, p.k_b, p.rho, p.alpha, p.beta, p.q_m, p.q_b) == (
        0.8, 0.4, 0.5, 1, 0.2, 0.04, 0.01, 0.6, 0.8)
    assert (p.w_max, p.k_w, p.d_o, p.d_c, p.layer) == (0.2, 1.0, 50, 400, 150)
    assert (p.nx, p.ny) == (80, 80)


@pytest.mark.parametrize(("field", "value", "needle"), [
    ("v", -1.0, "must be > 0"),
    ("rho", 1.5, "must be <= 1"),
    ("k_s", float("nan"), "finite"),
    ("Rs", "big", "must be a number"),
    ("boundary", 1, "true or false"),
])
def test_invalid_values_name_the_field(field, value, needle):
    with pytest.raises(ConfigError) as ei:
        Params(**{field: value})
    assert ei.value.field == field
    assert needle in str(ei.value)


def test_settings_parse_by_type_and_reject_unknown():
    """`--set NAME=VALUE` text goes through the one settings schema (deploy/settings.py)."""
    from antiflock_agents.mission import MissionSpec
    from deploy.settings import apply_settings, parse_text

    def with_text(*changes):
        return apply_settings(MissionSpec(), list(changes), parse=parse_text)

    p = with_text(("k_s", "0.7"), ("boundary", "off")).params
    assert p.k_s == 0.7 and p.boundary is False
    with pytest.raises(ConfigError, match="k_z: not a setting"):
        with_text(("k_z", "1"))
    with pytest.raises(ConfigError, match="alpha: must be a number"):
        with_text(("alpha", "fast"))
    with pytest.raises(ConfigError, match=r"params\.layer: leaves no inner region"):
        with_text(("params.layer", "5000"))


def test_frozen():
    with pytest.raises(AttributeError):
        Params().v = 3  # type: ignore[misc]


def test_layer_must_leave_an_inner_region():
    with pytest.raises(ConfigError, match="layer"):
        Params(layer=1000)
