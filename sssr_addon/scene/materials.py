"""What each material can reflect: its BSDFs, their roughness, whether it emits.

``analyse_material(material, threshold) -> MaterialInfo`` reads the node tree reachable from the
active material output (nodes.shader_nodes):

* A material "may reflect" when a Principled, Glossy (ShaderNodeBsdfAnisotropic), Metallic or Glass
  BSDF has roughness < threshold (strict, as the core), or a *linked* roughness (a texture may
  reach 0). A Principled BSDF only reflects when Specular IOR Level, Metallic or Coat is non-zero
  or linked (IOR level 0 and metallic 0 is pure diffuse).
* The Roughness AOV is fed from the socket that drives the glossiest reflective BSDF's Roughness
  input (linked roughness ranks first, then the lowest value): ``MaterialInfo`` names that node and
  input, and setup wires it. A Principled BSDF that only reflects through its clear coat (base
  rougher than the threshold) feeds the AOV from Coat Roughness instead. A BSDF inside a node group
  cannot be linked from outside: its inner default value is used and the plan warns.
* A material is emissive when an Emission shader, or a Principled BSDF's emission, has non-zero or
  linked strength and colour; setup makes its objects invisible to glossy rays (the glossy split).

``MaterialInfo.reasons`` is the plan's report on the material, one line per BSDF.
"""
from __future__ import annotations

from dataclasses import dataclass

from .nodes import active_output, shader_nodes, value_or_linked

GLOSSY_BSDFS = {"ShaderNodeBsdfPrincipled", "ShaderNodeBsdfAnisotropic",
                "ShaderNodeBsdfMetallic", "ShaderNodeBsdfGlass"}


@dataclass
class MaterialInfo:
    name: str
    reflective: bool
    reasons: list[str]
    emissive: bool
    # Node and input whose value drives the AOV; node None = the 1.0 fallback.
    roughness_node_name: str | None = None
    roughness_socket: str = "Roughness"
    roughness_in_group: bool = False


def analyse_material(material, roughness_threshold) -> MaterialInfo:
    """Can this material reflect within the threshold, is it emissive, what drives its roughness."""
    tree = material.node_tree
    if tree is None:
        return MaterialInfo(material.name, False, ["no node tree: Blender renders it diffuse"], False)
    output = active_output(tree, "ShaderNodeOutputMaterial")
    if output is None or output.inputs.get("Surface") is None:
        return MaterialInfo(material.name, False, ["no active material output"], False)
    shaders = shader_nodes(tree, output.inputs["Surface"])

    reasons: list[str] = []
    candidates = []  # (rank, order, node, in_group, roughness input)
    emissive = False
    for order, (node, in_group) in enumerate(shaders):
        kind = node.bl_idname
        if kind == "ShaderNodeEmission":
            strength, s_linked = value_or_linked(node, "Strength")
            colour, c_linked = value_or_linked(node, "Color")
            emissive |= (s_linked or strength > 0) and (c_linked or colour > 0)
            continue
        if kind == "ShaderNodeBsdfPrincipled":
            strength, s_linked = value_or_linked(node, "Emission Strength")
            colour, c_linked = value_or_linked(node, "Emission Color")
            emissive |= (s_linked or strength > 0) and (c_linked or colour > 0)
        if kind not in GLOSSY_BSDFS:
            continue
        label = f"{node.name} ({kind.removeprefix('ShaderNode')})"
        roughness, r_linked = value_or_linked(node, "Roughness")
        if kind == "ShaderNodeBsdfPrincipled":
            specular, sp_linked = value_or_linked(node, "Specular IOR Level")
            metallic, m_linked = value_or_linked(node, "Metallic")
            coat, co_linked = value_or_linked(node, "Coat Weight")
            coat_rough, cr_linked = value_or_linked(node, "Coat Roughness")
            lobes = []
            if sp_linked or specular > 0:
                lobes.append("specular" + (" (textured)" if sp_linked else f" {specular:.2f}"))
            if m_linked or metallic > 0:
                lobes.append("metallic" + (" (textured)" if m_linked else f" {metallic:.2f}"))
            if not lobes and not (co_linked or coat > 0):
                reasons.append(f"{label}: Specular IOR Level and Metallic are 0, diffuse only")
                continue
            if (co_linked or coat > 0) and (cr_linked or coat_rough < roughness_threshold) \
                    and not (r_linked or roughness < roughness_threshold):
                # The clear coat reflects even where the base is rough: the AOV carries the coat's
                # roughness, the sharp lobe SSSR can trace.
                reasons.append(f"{label}: coat may reflect (coat roughness "
                               f"{'textured' if cr_linked else f'{coat_rough:.2f}'})")
                candidates.append(((0 if cr_linked else 1, coat_rough), order, node, in_group,
                                   "Coat Roughness"))
                continue
            lobe_text = ", ".join(lobes) if lobes else "coat"
        else:
            lobe_text = "glossy lobe"
        if r_linked:
            reasons.append(f"{label}: textured roughness may reach 0 ({lobe_text})")
            candidates.append(((0, 0.0), order, node, in_group, "Roughness"))
        elif roughness < roughness_threshold:
            reasons.append(f"{label}: roughness {roughness:.2f} < threshold "
                           f"{roughness_threshold:.2f} ({lobe_text})")
            candidates.append(((1, roughness), order, node, in_group, "Roughness"))
        else:
            reasons.append(f"{label}: roughness {roughness:.2f} >= threshold {roughness_threshold:.2f}")
    if not shaders:
        reasons.append("nothing connected to the Surface output")
    elif not candidates and not any(n.bl_idname in GLOSSY_BSDFS for n, _ in shaders):
        reasons.append("no Principled/Glossy/Metallic/Glass BSDF: diffuse or emission only")
    info = MaterialInfo(material.name, bool(candidates), reasons, emissive)
    if candidates:
        _, _, node, in_group, socket = min(candidates, key=lambda c: (c[0], c[1]))
        info.roughness_node_name = node.name
        info.roughness_in_group = in_group
        info.roughness_socket = socket
    if emissive:
        info.reasons.append("emissive: made invisible to glossy rays (SSSR reflects it from screen)")
    return info
