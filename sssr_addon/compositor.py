"""The "SSSR" compositor node group (Blender 5.0: ``scene.compositing_node_group``).

An Image node reads the result EXR (outputs Composite, Reflection and the debug layers) so the
user can grade or mix it. Nodes this module makes carry the custom property ``sssr_managed`` and
are the only ones it ever changes:

* the scene has no compositor group: a new group "SSSR" is made and assigned, with the Image node
  and a Group Output fed by Composite;
* the scene already has one (the user's, or ours from an earlier run): only our tagged nodes are
  added or updated (the Image node, and in a group we made the link to its Group Output); the user's
  nodes and links are never deleted or rewired.
"""
import bpy

TAG = "sssr_managed"
GROUP_NAME = "SSSR"
IMAGE_NODE = "SSSR Result"
RESULT_IMAGE = "SSSR Result EXR"


def _tagged(tree, bl_idname):
    for node in tree.nodes:
        if node.get(TAG) and node.bl_idname == bl_idname:
            return node
    return None


def result_image(path):
    """The image data-block reading the result EXR (multilayer), reloaded for a new file."""
    path = str(path)
    img = bpy.data.images.get(RESULT_IMAGE)
    if img is not None and img.get(TAG):
        if bpy.path.abspath(img.filepath) != path:
            img.filepath = path
        img.reload()
    else:
        img = bpy.data.images.load(path, check_existing=False)
        img.name = RESULT_IMAGE
        img[TAG] = True
    return img


def update(scene, result_exr) -> bpy.types.NodeTree:
    """Build or update the SSSR nodes for `result_exr`; returns the compositor group."""
    img = result_image(result_exr)
    tree = scene.compositing_node_group
    ours = False
    if tree is None:
        tree = bpy.data.node_groups.new(GROUP_NAME, "CompositorNodeTree")
        tree[TAG] = True
        scene.compositing_node_group = tree
    ours = bool(tree.get(TAG))

    node = _tagged(tree, "CompositorNodeImage")
    if node is None:
        node = tree.nodes.new("CompositorNodeImage")
        node[TAG] = True
        node.name = IMAGE_NODE
        node.label = "SSSR Result (managed by the SSSR add-on)"
        node.location = (-400.0, 0.0)
    node.image = img

    if ours:
        if not any(s.in_out == "OUTPUT" and s.name == "Image" for s in tree.interface.items_tree
                   if getattr(s, "item_type", "SOCKET") == "SOCKET"):
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        out = _tagged(tree, "NodeGroupOutput")
        if out is None:
            out = tree.nodes.new("NodeGroupOutput")
            out[TAG] = True
            out.location = (0.0, 0.0)
        composite = node.outputs.get("Composite") or node.outputs.get("Reflection")
        target = out.inputs.get("Image")
        if composite is not None and target is not None and not target.is_linked:
            tree.links.new(composite, target)
    return tree
