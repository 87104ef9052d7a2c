"""Neural renders into the scene's render, in its compositor — the artist's compositor stays theirs.

For each view layer that renders neural objects, two float Images hold the merged neural render
of that layer at the frame being rendered (`final.py`): premultiplied RGBA and view depth (where a
ray's opacity first reached the depth threshold; docs/rendering.md §8). Per pixel, whichever is
nearer — that depth or the render's Z pass — is in front: two Alpha Over nodes make "volume over
scene" and "scene over volume", and a Z Combine (without its alpha mix, which is a straight-alpha
blend and would darken premultiplied colour) picks one by depth.

Where the volume enters: right after the Render Layers node of its view layer. Everything the
artist's nodes took from that node's Image output they now take from the composite, so their
grade, glare, lens distortion and file outputs apply to the neural volume as they do to a native
one, and their depth-based nodes still read the render's own Z pass.

A compositor that is off (Post Processing › Compositing off, no compositor node group in 5.0,
Use Nodes off in 4.x) stays off for the artist's nodes: the render gets a compositor of ours that
only lays the volume over each frame — in 5.0 a node group of our own for the duration of the
render; in 4.2–4.5, whose scene has one tree, the artist's nodes in that tree are muted for it.

Tear-down restores exactly what `snapshot` records (node set, links, mutes, switches, Z passes):
tests compare the two. Blender 5.0 keeps the compositor in a node group
(`scene.compositing_node_group`) ending in a Group Output; 4.2 to 4.5 in `scene.node_tree` ending
in a Composite node.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import bpy

from ..compat import COMPOSITOR_NODE_GROUP

PREFIX = "neuvol "
RENDER_LAYERS = "CompositorNodeRLayers"


@dataclass
class Layer:
    """One view layer's neural render at this frame, as the compositor reads it."""

    view_layer: str
    rgba: object   # bpy Image, premultiplied
    depth: object  # bpy Image, view depth in R, G and B


@dataclass
class Saved:
    """The compositor as it was (`snapshot`) and what set-up made for the render."""

    before: dict
    tree: object = None          # the tree the volume went into
    own_group: object = None     # 5.0: our node group while the artist's compositor is off
    muted: list = field(default_factory=list)


def is_on(scene) -> bool:
    """Whether the artist's compositor runs on the render."""
    if not scene.render.use_compositing:
        return False
    if COMPOSITOR_NODE_GROUP:
        return scene.compositing_node_group is not None
    return scene.use_nodes and scene.node_tree is not None


def _tree(scene):
    return scene.compositing_node_group if COMPOSITOR_NODE_GROUP else scene.node_tree


def _link_key(link) -> tuple:
    return (link.from_node.name, link.from_socket.identifier, link.to_node.name, link.to_socket.identifier)


def snapshot(scene) -> dict:
    """What the compositor is, as far as a render can change it (an empty 4.x tree counts as none)."""
    tree = _tree(scene)
    nodes = {} if tree is None else {n.name: (n.bl_idname, n.mute) for n in tree.nodes}
    return {
        "use_compositing": scene.render.use_compositing,
        "use_nodes": None if COMPOSITOR_NODE_GROUP else scene.use_nodes,
        "tree": None if tree is None or not nodes else tree.name,
        "nodes": nodes,
        "links": [] if tree is None else sorted(_link_key(link) for link in tree.links),
        "use_pass_z": {vl.name: vl.use_pass_z for vl in scene.view_layers},
    }


def _over_inputs(over):
    """(background, foreground) sockets: named in 5.0, (Fac, Image, Image) before."""
    if "Background" in over.inputs:
        return over.inputs["Background"], over.inputs["Foreground"]
    return over.inputs[1], over.inputs[2]


def _output(tree):
    """The tree's output node (Group Output in 5.0, Composite before), created when missing."""
    if COMPOSITOR_NODE_GROUP:
        if not any(s.in_out == "OUTPUT" for s in tree.interface.items_tree if s.item_type == "SOCKET"):
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        kind = "NodeGroupOutput"
    else:
        kind = "CompositorNodeComposite"
    return next((n for n in tree.nodes if n.bl_idname == kind), None) or tree.nodes.new(kind)


def render_layers_nodes(tree, scene) -> list:
    """The tree's live Render Layers nodes of `scene`."""
    return [n for n in tree.nodes if n.bl_idname == RENDER_LAYERS and not n.mute
            and (n.scene is None or n.scene == scene)]


def _first_render_layer(scene) -> str:
    return next((vl.name for vl in scene.view_layers if vl.use), scene.view_layers[0].name)


def view_layer_of(scene):
    """The view layer whose render the compositor's output shows (the first Render Layers node
    upstream of the output; without a running compositor, the first rendered view layer)."""
    tree = _tree(scene)
    if is_on(scene) and tree is not None:
        output = next((n for n in tree.nodes if n.bl_idname in ("NodeGroupOutput", "CompositorNodeComposite")), None)
        seen, todo = set(), [output] if output is not None else []
        while todo:
            node = todo.pop()
            if node.bl_idname == RENDER_LAYERS and node.layer in scene.view_layers:
                return scene.view_layers[node.layer]
            if node.name not in seen:
                seen.add(node.name)
                todo.extend(link.from_node for s in node.inputs for link in s.links)
    return scene.view_layers[_first_render_layer(scene)]


def _node(tree, kind: str, name: str, x: float, y: float):
    node = tree.nodes.new(kind)
    node.name = node.label = PREFIX + name
    node.location = x, y
    return node


def _composite(tree, render_layers, layer: Layer):
    """Our nodes laying `layer` over (and under) the image of `render_layers`; their output socket."""
    image, depth = render_layers.outputs["Image"], render_layers.outputs["Depth"]
    x, y, tag = render_layers.location.x + 250, render_layers.location.y - 300, render_layers.name
    links = tree.links
    rgba = _node(tree, "CompositorNodeImage", f"{tag} image", x, y)
    rgba.image = layer.rgba
    z = _node(tree, "CompositorNodeImage", f"{tag} depth", x, y - 150)
    z.image = layer.depth
    front = _node(tree, "CompositorNodeAlphaOver", f"{tag} in front", x + 200, y)
    behind = _node(tree, "CompositorNodeAlphaOver", f"{tag} behind", x + 200, y - 150)
    links.new(image, _over_inputs(front)[0])
    links.new(rgba.outputs["Image"], _over_inputs(front)[1])
    links.new(rgba.outputs["Image"], _over_inputs(behind)[0])
    links.new(image, _over_inputs(behind)[1])
    pick = _node(tree, "CompositorNodeZcombine", f"{tag} nearer", x + 400, y)
    if "Use Alpha" in pick.inputs:  # 5.0: options are inputs; anti-aliasing would blur the mask's edges
        pick.inputs["Use Alpha"].default_value = pick.inputs["Anti-Alias"].default_value = False
    else:
        pick.use_alpha = pick.use_antialias_z = False
    links.new(front.outputs[0], pick.inputs[0])
    links.new(z.outputs["Image"], pick.inputs[1])
    links.new(behind.outputs[0], pick.inputs[2])
    links.new(depth, pick.inputs[3])
    return pick.outputs[0]


def _render_layers(tree, scene, view_layer: str):
    node = _node(tree, RENDER_LAYERS, f"render layers {view_layer}", -400, 0)
    node.scene, node.layer = scene, view_layer
    return node


def set_up(scene, layers: dict[str, Layer]) -> Saved:
    """Put each view layer's neural render into the render (see the module docstring); returns
    what `tear_down` needs."""
    tear_down_nodes(scene)
    saved = Saved(before=snapshot(scene))
    if is_on(scene):
        tree = saved.tree = _tree(scene)
        for node in render_layers_nodes(tree, scene):
            layer = layers.get(node.layer)
            if layer is None:
                continue
            scene.view_layers[node.layer].use_pass_z = True
            takers = [link.to_socket for link in node.outputs["Image"].links]
            out = _composite(tree, node, layer)
            for socket in takers:
                tree.links.new(out, socket)
        return saved
    name = view_layer_of(scene).name
    if name not in layers:
        return saved
    if COMPOSITOR_NODE_GROUP:
        tree = saved.own_group = saved.tree = bpy.data.node_groups.new(PREFIX + "compositor", "CompositorNodeTree")
        scene.compositing_node_group = tree
    else:
        scene.use_nodes = True
        tree = saved.tree = scene.node_tree
        for node in tree.nodes:
            if not node.mute and node.bl_idname != "CompositorNodeComposite":
                node.mute = True
                saved.muted.append(node.name)
    scene.view_layers[name].use_pass_z = True
    output = _output(tree)
    tree.links.new(_composite(tree, _render_layers(tree, scene, name), layers[name]), output.inputs[0])
    scene.render.use_compositing = True
    return saved


def tear_down_nodes(scene) -> None:
    """Our nodes out of the scene's tree (left by a render that never finished)."""
    tree = _tree(scene)
    if tree is not None:
        for node in [n for n in tree.nodes if n.name.startswith(PREFIX)]:
            tree.nodes.remove(node)


def tear_down(scene, saved: Saved | None) -> None:
    """Undo `set_up`: the compositor is again exactly `saved.before`."""
    tear_down_nodes(scene)
    if saved is None:
        return
    before = saved.before
    if saved.own_group is not None:
        scene.compositing_node_group = bpy.data.node_groups.get(before["tree"]) if before["tree"] else None
        bpy.data.node_groups.remove(saved.own_group)
    tree = saved.tree
    if tree is not None and saved.own_group is None:
        for name in saved.muted:
            tree.nodes[name].mute = False
        for node in list(tree.nodes):
            if node.name not in before["nodes"]:
                tree.nodes.remove(node)  # e.g. the nodes Use Nodes gives a 4.x scene without a tree
        want = set(map(tuple, before["links"]))
        for link in list(tree.links):
            if _link_key(link) not in want:
                tree.links.remove(link)
        have = {_link_key(link) for link in tree.links}
        for a, out, b, inp in sorted(want - have):
            source = next(s for s in tree.nodes[a].outputs if s.identifier == out)
            target = next(s for s in tree.nodes[b].inputs if s.identifier == inp)
            tree.links.new(source, target)
    scene.render.use_compositing = before["use_compositing"]
    if not COMPOSITOR_NODE_GROUP:
        scene.use_nodes = before["use_nodes"]
    for vl in scene.view_layers:
        if vl.name in before["use_pass_z"]:
            vl.use_pass_z = before["use_pass_z"][vl.name]
