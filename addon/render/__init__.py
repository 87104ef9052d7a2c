"""Neural volumes on screen and in renders: the viewport preview, F12/animation/farm renders
(ray-marched and composited, or decoded into native volumes), the GLSL backend on Blender's
`gpu` module, and the inputs every renderer takes from an object's Look settings."""
