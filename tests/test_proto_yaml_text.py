"""YAML in and out: order kept on every PyYAML (3.13 on the board sorts and has no sort_keys), bombs refused."""
import pytest
import yaml
from edgepose.proto import yaml_text
from edgepose.proto.config import ConfigError, parse_sensor_config
from edgepose.proto.config_schema import _show

LAUGHS = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    "%s: &%s [%s]\n" % (name, name, ", ".join(["*" + prev] * 10))
    for prev, name in zip("abcdefgh", "bcdefghi"))


def test_dump_keeps_insertion_order_and_round_trips():
    doc = {"zeta": 1, "alpha": {"y": [1, 2], "b": None}, "mid": "text"}
    text = yaml_text.dump(doc, default_flow_style=False)
    assert [line.split(":")[0] for line in text.splitlines() if not line.startswith(" ")] == ["zeta", "alpha", "mid"]
    assert yaml.safe_load(text) == doc
    assert yaml_text.load(text) == doc


def test_load_plain_documents_like_safe_load():
    text = "a: 1\nb: [1, 2, {c: d}]\nshared: &s {k: v}\nagain: *s\n"
    assert yaml_text.load(text) == yaml.safe_load(text)
    assert yaml_text.load("") is None
    with pytest.raises(yaml.YAMLError):
        yaml_text.load("a: [1, 2")
    with pytest.raises(yaml.YAMLError):
        yaml_text.load("!!python/object/apply:os.system ['true']")


def test_billion_laughs_is_refused_before_construction():
    assert len(LAUGHS) < 700
    with pytest.raises(yaml_text.YamlLimitError, match="expands to more than"):
        yaml_text.load(LAUGHS)
    small = yaml_text.load(LAUGHS, max_nodes=10 ** 12)     # the same text under a huge bound: shared objects
    assert len(small["i"]) == 10


def test_recursive_and_deep_documents_are_refused():
    with pytest.raises(yaml_text.YamlLimitError, match="recursive"):
        yaml_text.load("a: &a [1, *a]\n")
    with pytest.raises(yaml_text.YamlLimitError, match="deeper"):
        yaml_text.load("[" * 100 + "]" * 100)
    assert yaml_text.load("[" * 10 + "]" * 10) == [[[[[[[[[[]]]]]]]]]]


def test_config_with_a_bomb_is_a_config_error_naming_the_source():
    with pytest.raises(ConfigError, match="offer.yaml: expands to more than"):
        parse_sensor_config(LAUGHS, "offer.yaml")


def test_error_preview_is_bounded_for_shared_structures():
    shared = [1] * 10
    for _ in range(30):
        shared = [shared] * 10        # 10**30 leaves if printed in full
    assert len(_show(shared)) <= 80
