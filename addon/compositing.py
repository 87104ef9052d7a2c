"""Composite the neural render over the regular render result in the scene's compositor.

An Alpha Over node takes whatever fed the compositor's output (the Render Layers image in a
fresh scene) as background and the "Neural Volume Render" Image as foreground, so an F12 render
shows the scene with the neural volume in front. The image is premultiplied, which is what Alpha
Over expects by default. Blender 5.0 keeps the compositor in a node group
(`scene.compositing_node_group`) ending in a Group Output; 4.2 to 4.5 in `scene.node_tree`
ending in a Composite node.
"""
from __future__ import annotations

import bpy

from .compat import COMPOSITOR_NODE_GROUP

IMAGE_NODE = "Neural Volume Image"
OVER_NODE = "Neural Volume Over"


def compositor_tree(scene):
    """The scene's compositor node tree and its output node, created when missing."""
    if COMPOSITOR_NODE_GROUP:
        tree = scene.compositing_node_group
        if tree is None:
            tree = bpy.data.node_groups.new(f"{scene.name} Compositing", "CompositorNodeTree")
            scene.compositing_node_group = tree
        if not any(s.in_out == "OUTPUT" for s in tree.interface.items_tree if s.item_type == "SOCKET"):
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        output = next((n for n in tree.nodes if n.bl_idname == "NodeGroupOutput"), None) \
            or tree.nodes.new("NodeGroupOutput")
    else:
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


def composite_over_render(scene, image) -> None:
    """Put `image` in front of the render result (idempotent: reuses its nodes on later calls)."""
    tree, output = compositor_tree(scene)
    nodes, links = tree.nodes, tree.links
    over = nodes.get(OVER_NODE)
    if over is None:
        target = output.inputs[0]
        background = target.links[0].from_socket if target.is_linked else None
        if background is None:
            layers = next((n for n in nodes if n.bl_idname == "CompositorNodeRLayers"), None) \
                or nodes.new("CompositorNodeRLayers")
            background = layers.outputs["Image"]
        over = nodes.new("CompositorNodeAlphaOver")
        over.name = over.label = OVER_NODE
        over.location = output.location.x - 200, output.location.y
        links.new(background, _over_inputs(over)[0])
        links.new(over.outputs[0], target)
    source = nodes.get(IMAGE_NODE)
    if source is None:
        source = nodes.new("CompositorNodeImage")
        source.name = source.label = IMAGE_NODE
        source.location = over.location.x - 250, over.location.y - 200
        links.new(source.outputs["Image"], _over_inputs(over)[1])
    source.image = image


def remove_composite(scene) -> None:
    """Undo `composite_over_render`: the Alpha Over's background feeds the output again and our
    nodes go (turning *Composite over Render* off)."""
    tree = scene.compositing_node_group if COMPOSITOR_NODE_GROUP else scene.node_tree
    if tree is None:
        return
    over, source = tree.nodes.get(OVER_NODE), tree.nodes.get(IMAGE_NODE)
    if over is not None:
        background = _over_inputs(over)[0]
        upstream = background.links[0].from_socket if background.is_linked else None
        targets = [link.to_socket for link in over.outputs[0].links]
        tree.nodes.remove(over)
        if upstream is not None:
            for target in targets:
                tree.links.new(upstream, target)
    if source is not None:
        tree.nodes.remove(source)
