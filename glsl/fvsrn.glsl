/* fV-SRN (docs/model.md) for one sample per fragment, in float32: the Fourier encoding, the
 * latent grid of a keyframe pair, the hidden layers and the output. Shapes are compile-time
 * defines (core/backends/glsl.py: NV_C channels, NV_L hidden layers, NV_F latent features,
 * NV_M Fourier features, NV_ACT activation, NV_WEIGHTS_UBO), so the loops have constant bounds.
 *
 * Resources (declared by the create-info): `frame` (FrameData uniform buffer), `net` (NetData,
 * the weights, when they fit a uniform buffer) or `weights` (an RGBA32F texture otherwise),
 * `latent_a` / `latent_b` (the two keyframes' RGBA8 grids, each feature quadruple stacked along z).
 */

/* The i-th vec4 of the packed weights (core/backends/glsl.py: packed_weights). `i` is always a
 * constant: the generated network below is fully unrolled. */
#if NV_WEIGHTS_UBO
#  define W(i) net.w[i]
#else
#  define W(i) texelFetch(weights, ivec2((i) % 4096, (i) / 4096), 0)
#endif

float act(float x)
{
#if NV_ACT == 3
  return max(x, 0.0);
#else
  float s = sin(x);
#  if NV_ACT == 0
  return 0.5 * x + s * s;
#  elif NV_ACT == 1
  return x + s * s;
#  else
  return s;
#  endif
#endif
}

vec4 act(vec4 x)
{
#if NV_ACT == 3
  return max(x, vec4(0.0));
#else
  vec4 s = sin(x);
#  if NV_ACT == 0
  return 0.5 * x + s * s;
#  elif NV_ACT == 1
  return x + s * s;
#  else
  return s;
#  endif
#endif
}

/* One texel of keyframe `which` (0: latent_a, 1: latent_b; a constant wherever it is called). */
vec4 latent_texel(int which, ivec3 p)
{
  return which == 0 ? texelFetch(latent_a, p, 0) : texelFetch(latent_b, p, 0);
}

/* Trilinear over texel centres with clamping (the texture convention, docs/model.md), exact
 * weights as on the CPU; feature quadruple `t`. Written out, not looped: software rasterisers
 * (Mesa's llvmpipe) stop a fragment after 65535 loop iterations in all. */
vec4 latent_trilerp(int which, int t, vec3 u)
{
  ivec3 res = frame.lat_res.xyz;
  vec3 g = clamp(u * vec3(res) - 0.5, vec3(0.0), vec3(res - 1));
  ivec3 i0 = min(ivec3(g), res - 2);  /* res >= 2 (NetworkConfig) */
  vec3 f = g - vec3(i0);
  ivec3 b = ivec3(i0.x, i0.y, i0.z + t * res.z);
  vec4 x00 = mix(latent_texel(which, b), latent_texel(which, b + ivec3(1, 0, 0)), f.x);
  vec4 x10 = mix(latent_texel(which, b + ivec3(0, 1, 0)), latent_texel(which, b + ivec3(1, 1, 0)), f.x);
  vec4 x01 = mix(latent_texel(which, b + ivec3(0, 0, 1)), latent_texel(which, b + ivec3(1, 0, 1)), f.x);
  vec4 x11 = mix(latent_texel(which, b + ivec3(0, 1, 1)), latent_texel(which, b + ivec3(1)), f.x);
  return mix(mix(x00, x10, f.y), mix(x01, x11, f.y), f.z);
}

/* The latent features of quadruple t at u: the keyframe pair decoded (lo + scale * texel, per
 * channel) and mixed at the frame's time. */
vec4 latent(int t, vec3 u)
{
  vec4 z = frame.affine[t] + latent_trilerp(0, t, u) * frame.affine[NV_F / 4 + t];
  if (frame.lat_mix.x != 0.0) {
    vec4 zb = frame.affine[2 * (NV_F / 4) + t] + latent_trilerp(1, t, u) * frame.affine[3 * (NV_F / 4) + t];
    z = mix(z, zb, frame.lat_mix.x);
  }
  return z;
}

/* float network(vec3 u): the unclamped output (normalised density), generated per shape. */
//@NETWORK@

/* The field (docs/rendering.md): the network clamped to [0, 1]. */
float density(vec3 u)
{
  return clamp(network(u), 0.0, 1.0);
}
