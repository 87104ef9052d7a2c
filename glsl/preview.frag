/* The CPU preview (premultiplied RGBA) drawn into the 3D view, depth-tested against the scene:
 * each pixel carries the depth-buffer value of the view depth where the volume's opacity first
 * reached the renderer's depth threshold (docs/rendering.md, section 8; converted on the CPU by
 * overlay.window_depth), so a mesh in front hides the volume and one behind shows through where
 * the volume is thin. */
void main()
{
  vec4 c = texture(image, uv);
  if (c.a <= 0.0) {
    discard;
  }
  gl_FragDepth = texture(window_depth, uv).r;
  color = c;
}
