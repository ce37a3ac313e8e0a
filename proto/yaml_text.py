"""YAML in and out, the same on Debian 10's PyYAML 3.13 (the board) and on current PyYAML.

- `dump` keeps the mappings' insertion order. PyYAML 3.13 has no `sort_keys` (passing it raises TypeError) and
  sorts every mapping; its representer sorts only what has `.items()`, so handing it the item list keeps the order.
- `load` is `yaml.safe_load` with bounds on what a document may expand to. Anchors and aliases let a few hundred
  bytes stand for billions of nodes (the "billion laughs"); PyYAML builds them as shared objects, cheap to load
  but not to walk, print or validate. The composed node graph is checked first: the size it expands to (every
  alias counted as the whole subtree it names, memoised, so the check is linear in the graph) and its nesting
  depth, and recursive aliases are refused outright.
"""
from typing import Any, Dict, List

import yaml

MAX_EXPANDED_NODES = 100000
MAX_DEPTH = 64


class YamlLimitError(ValueError):
    """A YAML document expands past the bounds; the text says by how much and what is allowed."""


class _OrderedSafeDumper(yaml.SafeDumper):
    """SafeDumper that writes mappings in insertion order on every PyYAML version."""


def _represent_ordered(dumper: yaml.SafeDumper, data: Dict[Any, Any]) -> yaml.MappingNode:
    return dumper.represent_mapping("tag:yaml.org,2002:map", list(data.items()))


_OrderedSafeDumper.add_representer(dict, _represent_ordered)


def dump(data: Any, stream=None, **options: Any):
    """`yaml.safe_dump` with insertion order kept; `options` as safe_dump's (default_flow_style, ...)."""
    return yaml.dump(data, stream, Dumper=_OrderedSafeDumper, **options)


def _expanded_size(root: yaml.Node, max_nodes: int, max_depth: int) -> int:
    """Nodes `root` expands to, with aliases unshared; raises YamlLimitError past the bounds or on a cycle."""
    sizes = {}      # type: Dict[int, int]
    on_path = set()
    stack = [(root, 0, False)]   # type: List[Any]
    while stack:
        node, depth, children_done = stack.pop()
        key = id(node)
        if children_done:
            on_path.discard(key)
            total = 1
            for child in _children(node):
                total += sizes[id(child)]
            if total > max_nodes:
                raise YamlLimitError("expands to more than %d nodes (anchors and aliases count as copies): "
                                     "write the values out, or split the document" % max_nodes)
            sizes[key] = total
            continue
        if key in sizes:
            continue
        if key in on_path:
            raise YamlLimitError("an alias refers to a node that contains it (a recursive document)")
        if depth > max_depth:
            raise YamlLimitError("nested deeper than %d levels" % max_depth)
        on_path.add(key)
        stack.append((node, depth, True))
        for child in _children(node):
            if id(child) not in sizes:
                stack.append((child, depth + 1, False))
    return sizes[id(root)]


def _children(node: yaml.Node) -> List[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    return []


def load(text: str, max_nodes: int = MAX_EXPANDED_NODES, max_depth: int = MAX_DEPTH) -> Any:
    """Parse one YAML document with the safe constructor, after checking the bounds; None for an empty one.

    Raises yaml.YAMLError for malformed text and YamlLimitError for a document past the bounds."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, max_nodes, max_depth)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def error_text(error: Exception) -> str:
    """What follows "not valid YAML" for `error`, in one line: " at line L, column C: problem" where the parser
    marked a place (its own message spans lines and draws the line beneath), else ": " and the message folded."""
    mark = getattr(error, "problem_mark", None)
    where = " at line %d, column %d: " % (mark.line + 1, mark.column + 1) if mark is not None else ": "
    return where + " ".join(str(getattr(error, "problem", None) or error).split())
