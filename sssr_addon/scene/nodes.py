"""Walking Cycles shader node trees: the active output, the shaders behind a socket, input values.

Materials (which BSDFs can reflect, what drives their roughness) and the world (its Background
colour) are read the same way: follow enabled links back from the active output, through reroutes,
Mix/Add Shader nodes and node groups, to the shader nodes, and read each input's value and whether
something is linked into it.
"""


def linked_from(socket):
    """The (node, socket) feeding `socket` through enabled links, skipping reroutes; None if unlinked."""
    for _ in range(64):
        links = [l for l in socket.links if not l.is_muted and l.is_valid]
        if not links:
            return None
        link = links[0]
        if link.from_node.bl_idname == "NodeReroute":
            socket = link.from_node.inputs[0]
            continue
        return link.from_node, link.from_socket
    return None


def active_output(tree, output_type):
    outputs = [n for n in tree.nodes if n.bl_idname == output_type and not n.mute]
    for wanted in (("CYCLES",), ("ALL",)):
        for node in outputs:
            if getattr(node, "target", "ALL") in wanted and getattr(node, "is_active_output", True):
                return node
    for node in outputs:
        if getattr(node, "target", "ALL") in ("ALL", "CYCLES"):
            return node
    return None


def shader_nodes(tree, socket, in_group=False, depth=0):
    """BSDF-like nodes reachable from a shader socket, depth first: [(node, in_group)]."""
    found = []
    feed = linked_from(socket)
    if feed is None or depth > 32:
        return found
    node, from_socket = feed
    if node.mute:
        return found
    if node.bl_idname in ("ShaderNodeMixShader", "ShaderNodeAddShader"):
        for inp in node.inputs:
            if inp.type == "SHADER":
                found += shader_nodes(tree, inp, in_group, depth + 1)
    elif node.bl_idname == "ShaderNodeGroup" and node.node_tree is not None:
        group_out = next((n for n in node.node_tree.nodes
                          if n.bl_idname == "NodeGroupOutput" and n.is_active_output), None)
        if group_out is not None:
            for inp in group_out.inputs:
                if inp.type == "SHADER" and inp.identifier == from_socket.identifier:
                    found += shader_nodes(node.node_tree, inp, True, depth + 1)
    else:
        found.append((node, in_group))
    return found


def _input(node, name):
    return node.inputs.get(name)


def value_or_linked(node, name):
    """(value, linked) of an input; value is the scalar default (colours: max component)."""
    socket = _input(node, name)
    if socket is None:
        return None, False
    linked = linked_from(socket) is not None
    value = socket.default_value
    try:
        value = max(float(v) for v in value[:3])
    except TypeError:
        value = float(value)
    return value, linked
