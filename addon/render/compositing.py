"""Depth-aware compositing of neural renders into the scene's render, in its compositor.

For each neural object (`final.py`), two float Images hold its render at the frame being
rendered: premultiplied RGBA and view depth (the renderer's, where the ray's opacity first
reached the depth threshold; see docs/rendering.md §8). Per pixel, whichever is nearer — that
depth or the render's Z pass — is in front: two Alpha Over nodes make "volume over scene" and
"scene over volume", and a Z Combine (without its alpha mix, which is a straight-alpha blend and
would darken premultiplied colour) picks one of the two by depth. Objects chain: each one's
result and the nearer depth feed the next.

The nodes are ours (their names start with PREFIX): built when a render starts, between whatever
fed the compositor's output and that output, and taken out again afterwards, leaving the
artist's tree as it was. Blender 5.0 keeps the compositor in a node group
(`scene.compositing_node_group`) ending in a Group Output; 4.2 to 4.5 in `scene.node_tree` ending
in a Composite node.
"""
from __future__ import annotations

from dataclasses import dataclass

import bpy

from ..compat import COMPOSITOR_NODE_GROUP

PREFIX = "neuvol "


@dataclass
class Layer:
    """One neural object's render at this frame, as the compositor reads it."""

    name: str
    rgba: object   # bpy Image, premultiplied
    depth: object  # bpy Image, view depth in R, G and B


@dataclass
class Saved:
    """What setting up changed in the scene, so that tearing down puts it back."""

    tree_created: bool
    use_nodes: bool
    use_compositing: bool
    use_pass_z: dict


def compositor_tree(scene, create: bool = True):
    """The scene's compositor node tree and its output node (created when missing and `create`)."""
    if COMPOSITOR_NODE_GROUP:
        tree = scene.compositing_node_group
        if tree is None:
            if not create:
                return None, None
            tree = bpy.data.node_groups.new(f"{scene.name} Compositing", "CompositorNodeTree")
            scene.compositing_node_group = tree
        if not any(s.in_out == "OUTPUT" for s in tree.interface.items_tree if s.item_type == "SOCKET"):
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        output = next((n for n in tree.nodes if n.bl_idname == "NodeGroupOutput"), None) \
            or tree.nodes.new("NodeGroupOutput")
    else:
        if scene.node_tree is None and not create:
            return None, None
        scene.use_nodes = True
        tree = scene.node_tree
        output = next((n for n in tree.nodes if n.bl_idname == "CompositorNodeComposite"), None) \
            or tree.nodes.new("CompositorNodeComposite")
    return tree, output


def _over_inputs(over):
    """(background, foreground) sockets: named in 5.0, (Fac, Image, Image) before."""
    if "Background" in over.inputs:
        return over.inputs["Background"], over.inputs["Foreground"]
    return over.inputs[1], over.inputs[2]


def _render_layers(tree, upstream):
    """The Render Layers node the result comes from: the one upstream of the output, else the first."""
    seen, todo = set(), [upstream.node] if upstream is not None else []
    while todo:
        node = todo.pop()
        if node.bl_idname == "CompositorNodeRLayers":
            return node
        if node.name in seen:
            continue
        seen.add(node.name)
        todo.extend(link.from_node for s in node.inputs for link in s.links)
    return next((n for n in tree.nodes if n.bl_idname == "CompositorNodeRLayers"), None) \
        or tree.nodes.new("CompositorNodeRLayers")


def view_layer_of(scene):
    """The view layer whose render the compositor shows (that of its Render Layers node)."""
    tree, output = compositor_tree(scene, create=False)
    if tree is not None:
        target = output.inputs[0]
        layers = _render_layers(tree, target.links[0].from_socket if target.is_linked else None)
        if layers.layer in scene.view_layers:
            return scene.view_layers[layers.layer]
    return scene.view_layers[0]


def _node(tree, kind: str, name: str, x: float, y: float):
    node = tree.nodes.new(kind)
    node.name = node.label = PREFIX + name
    node.location = x, y
    return node


def set_up(scene, layers: list[Layer]) -> Saved:
    """Insert the depth-aware composite of `layers` (front to back does not matter) before the
    compositor's output; returns what to restore."""
    saved = Saved(tree_created=(scene.compositing_node_group is None) if COMPOSITOR_NODE_GROUP
                  else (scene.node_tree is None),
                  use_nodes=True if COMPOSITOR_NODE_GROUP else scene.use_nodes,
                  use_compositing=scene.render.use_compositing,
                  use_pass_z={vl.name: vl.use_pass_z for vl in scene.view_layers})
    tear_down_nodes(scene)
    tree, output = compositor_tree(scene)
    target = output.inputs[0]
    upstream = target.links[0].from_socket if target.is_linked else None
    render_layers = _render_layers(tree, upstream)
    scene.view_layers[render_layers.layer].use_pass_z = True
    image = upstream if upstream is not None else render_layers.outputs["Image"]
    depth = render_layers.outputs["Depth"]
    x, y = output.location.x, output.location.y
    links = tree.links
    for i, layer in enumerate(layers):
        x0 = x - 700 + 40 * i
        rgba = _node(tree, "CompositorNodeImage", f"{layer.name} image", x0 - 400, y - 250 * (i + 1))
        rgba.image = layer.rgba
        z = _node(tree, "CompositorNodeImage", f"{layer.name} depth", x0 - 400, y - 250 * (i + 1) - 120)
        z.image = layer.depth
        front = _node(tree, "CompositorNodeAlphaOver", f"{layer.name} in front", x0 - 200, y - 250 * i)
        behind = _node(tree, "CompositorNodeAlphaOver", f"{layer.name} behind", x0 - 200, y - 250 * i - 120)
        links.new(image, _over_inputs(front)[0])
        links.new(rgba.outputs["Image"], _over_inputs(front)[1])
        links.new(rgba.outputs["Image"], _over_inputs(behind)[0])
        links.new(image, _over_inputs(behind)[1])
        pick = _node(tree, "CompositorNodeZcombine", f"{layer.name} nearer", x0, y - 250 * i)
        if "Use Alpha" in pick.inputs:  # 5.0: options are inputs; anti-aliasing would blur the mask's edges
            pick.inputs["Use Alpha"].default_value = pick.inputs["Anti-Alias"].default_value = False
        else:
            pick.use_alpha = pick.use_antialias_z = False
        links.new(front.outputs[0], pick.inputs[0])
        links.new(z.outputs["Image"], pick.inputs[1])
        links.new(behind.outputs[0], pick.inputs[2])
        links.new(depth, pick.inputs[3])
        image, depth = pick.outputs[0], pick.outputs[1]
    links.new(image, target)
    scene.render.use_compositing = True
    return saved


def tear_down_nodes(scene) -> None:
    """Take our nodes out; what fed the first of them feeds the output again."""
    tree, output = compositor_tree(scene, create=False)
    if tree is None:
        return
    ours = [n for n in tree.nodes if n.name.startswith(PREFIX)]
    if not ours:
        return
    upstream = None
    for node in ours:  # the scene's image enters at a "behind" node's foreground
        if node.name.endswith(" behind"):
            fg = _over_inputs(node)[1]
            if fg.is_linked and not fg.links[0].from_node.name.startswith(PREFIX):
                upstream = fg.links[0].from_socket
    for node in ours:
        tree.nodes.remove(node)
    if upstream is not None:
        tree.links.new(upstream, output.inputs[0])


def tear_down(scene, saved: Saved | None) -> None:
    """Undo `set_up`: our nodes go, and what it switched on is as it was."""
    tear_down_nodes(scene)
    if saved is None:
        return
    scene.render.use_compositing = saved.use_compositing
    for vl in scene.view_layers:
        if vl.name in saved.use_pass_z:
            vl.use_pass_z = saved.use_pass_z[vl.name]
    if saved.tree_created:
        if COMPOSITOR_NODE_GROUP:
            tree = scene.compositing_node_group
            scene.compositing_node_group = None
            if tree is not None and tree.users == 0:
                bpy.data.node_groups.remove(tree)
        else:
            scene.use_nodes = saved.use_nodes
    elif not COMPOSITOR_NODE_GROUP:
        scene.use_nodes = saved.use_nodes
