/* The preview (premultiplied, scene-linear RGBA) drawn into the 3D view, depth-tested against the
 * scene: each pixel carries the depth-buffer value of the view depth where the volume's opacity
 * first reached the renderer's depth threshold (docs/rendering.md, section 8; converted on the CPU
 * by viewport.window_depth), so a mesh in front hides the volume and one behind shows through where
 * the volume is thin.
 *
 * A draw handler draws in display space, after the view's colour management, so the colour goes
 * through the scene's here as Blender's OpenColorIO processor does it: exposure in scene linear,
 * then look, view transform and display (`display_lut`, on the shaper grid of
 * addon/render/display.py, which defines LUT_SIZE, LUT_LOG_MIN and LUT_LOG_MAX), then gamma. A
 * framebuffer that stores sRGB (`srgbTarget`, set by Blender at bind) encodes what it is given, as
 * the 3D view's overlay buffer does, so it is given linear values. */

vec3 srgb_to_linear(vec3 c)
{
  c = max(c, vec3(0.0));
  return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(vec3(0.04045), c));
}

vec3 lut_texel(ivec3 i)
{
  return texelFetch(display_lut, i, 0).rgb;
}

vec3 to_display(vec3 c)
{
  vec3 u = (log2(max(c, vec3(0.0)) + exp2(LUT_LOG_MIN)) - LUT_LOG_MIN) / (LUT_LOG_MAX - LUT_LOG_MIN);
  u = clamp(u, 0.0, 1.0) * float(LUT_SIZE - 1);
  ivec3 i = min(ivec3(u), ivec3(LUT_SIZE - 2));
  vec3 f = u - vec3(i);
  vec3 x00 = mix(lut_texel(i), lut_texel(i + ivec3(1, 0, 0)), f.x);
  vec3 x10 = mix(lut_texel(i + ivec3(0, 1, 0)), lut_texel(i + ivec3(1, 1, 0)), f.x);
  vec3 x01 = mix(lut_texel(i + ivec3(0, 0, 1)), lut_texel(i + ivec3(1, 0, 1)), f.x);
  vec3 x11 = mix(lut_texel(i + ivec3(0, 1, 1)), lut_texel(i + ivec3(1, 1, 1)), f.x);
  return mix(mix(x00, x10, f.y), mix(x01, x11, f.y), f.z);
}

void main()
{
  vec4 c = texture(image, uv);
  if (c.a <= 0.0) {
    discard;
  }
#ifdef COMPARE_DEPTH
  /* No gl_FragDepth on this GPU backend (viewport.writes_depth): the depth test, by hand. */
  if (texture(window_depth, uv).r > texture(scene_depth, uv).r) {
    discard;
  }
#else
  gl_FragDepth = texture(window_depth, uv).r;
#endif
  vec3 shown = pow(max(to_display(c.rgb * exposure_scale), vec3(0.0)), vec3(inverse_gamma));
  color = vec4(srgbTarget ? srgb_to_linear(shown) : shown, c.a);
}
