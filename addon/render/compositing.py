"""Neural renders into the scene's render, in its compositor — the artist's compositor stays theirs.

For each view layer that renders neural objects, `final.py` marches the layer's volumes at the
frame being rendered in SLABS slabs of view depth between the nearest and the farthest point of
their boxes, and fills one float Image per slab (premultiplied RGBA of that slab alone) and one
with the slabs' depth range (R: the first slab's near depth d0, G: 1 / slab thickness). Per pixel
the compositor lays each slab over the scene as far as it lies in front of the render's surface
(the Z pass Z): with u = (Z − d0) / thickness, slab k's factor is clamp(u − k, 0, 1), and from the
farthest slab to the nearest, Alpha Over (premultiplied, that factor) puts it over what is behind.
So the volume in front of a surface covers it and the volume behind it is hidden — a plane through
the middle of a cloud shows the front half over the plane — to within the part of one slab, which
is interpolated linearly; a wall behind the cloud shows through all of it, a pillar in front hides
it. Image pixels are read when the compositor runs (after the last view layer); node values are
copied when the render starts, which is why the per-frame depths travel in an Image.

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

from ..compat import COMPOSITOR_NODE_GROUP, COMPOSITOR_MATH

PREFIX = "neuvol "
RENDER_LAYERS = "CompositorNodeRLayers"


@dataclass
class Layer:
    """One view layer's neural render at this frame, as the compositor reads it."""

    view_layer: str
    slabs: list    # bpy Images, premultiplied RGBA of each slab of depth, nearest first
    range: object  # bpy Image: R the first slab's near view depth, G 1 / slab thickness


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
    """(factor, background, foreground) sockets: named in 5.0, (Fac, Image, Image) before."""
    if "Background" in over.inputs:
        return over.inputs["Factor"], over.inputs["Background"], over.inputs["Foreground"]
    return over.inputs[0], over.inputs[1], over.inputs[2]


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


def _math(tree, name: str, operation: str, x: float, y: float, clamp: bool = False):
    node = _node(tree, COMPOSITOR_MATH, name, x, y)
    node.operation, node.use_clamp = operation, clamp
    return node


def _composite(tree, render_layers, layer: Layer):
    """Our nodes laying `layer`'s slabs over the image of `render_layers` as far as each lies in
    front of its Z pass (the module docstring); their output socket."""
    image, depth = render_layers.outputs["Image"], render_layers.outputs["Depth"]
    x, y, tag = render_layers.location.x + 250, render_layers.location.y - 300, render_layers.name
    links = tree.links
    span = _node(tree, "CompositorNodeImage", f"{tag} depths", x, y)
    span.image = layer.range
    split = _node(tree, "CompositorNodeSeparateColor", f"{tag} split", x + 200, y)
    links.new(span.outputs["Image"], split.inputs[0])
    behind = _math(tree, f"{tag} past d0", "SUBTRACT", x + 400, y)
    links.new(depth, behind.inputs[0])
    links.new(split.outputs["Red"], behind.inputs[1])
    u = _math(tree, f"{tag} in slabs", "MULTIPLY", x + 600, y)
    links.new(behind.outputs[0], u.inputs[0])
    links.new(split.outputs["Green"], u.inputs[1])
    out = image
    for k in reversed(range(len(layer.slabs))):
        row = y - 200 * (len(layer.slabs) - k)
        slab = _node(tree, "CompositorNodeImage", f"{tag} slab {k}", x, row)
        slab.image = layer.slabs[k]
        part = _math(tree, f"{tag} slab {k} in front", "SUBTRACT", x + 600, row, clamp=True)
        links.new(u.outputs[0], part.inputs[0])
        part.inputs[1].default_value = float(k)
        over = _node(tree, "CompositorNodeAlphaOver", f"{tag} slab {k} over", x + 800, row)
        factor, background, foreground = _over_inputs(over)
        links.new(part.outputs[0], factor)
        links.new(out, background)
        links.new(slab.outputs["Image"], foreground)
        out = over.outputs[0]
    return out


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
