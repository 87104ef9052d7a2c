// Ray marcher with the network fused in (docs/rendering.md is normative; the CPU renderer in
// core/render/cpu_renderer.py + core/render/wavefront.py is the reference). One thread per pixel, a warp is an 8x4
// pixel tile and takes one sample per ray per iteration together, because the network is
// warp-collective; lanes whose ray is finished evaluate a dummy position and ignore it.
// Ray set-up is float64 like the host reference; the march itself is float32 with explicit
// round-to-nearest operations where the reference's numpy expressions would otherwise be
// contracted into FMAs.
#include "fvsrn.cuh"

#ifndef NV_MODE
#error "compile with -DNV_MODE (0 dvr, 1 iso)"
#endif

// core/backends/cuda_abi.py:params_struct mirrors this struct (8-byte fields first).
struct RenderParams {
  nv::Latent lat;
  const uint4* blob;
  const float* affine;
  const float4* tf;        // TF texture, tf_res texels
  const float4* tf_slope;  // T[i+1] - T[i] (0 for the last texel), as the CPU precomputes
  const int* skip;         // per brick: 0 occupied, else chessboard distance to occupied; null: no skipping
  float* rgba;             // (H, W, 4)
  float* depth;            // (H, W)
  double inv_pv[16];       // inverse(P V), row-major
  double inv_box[16];      // inverse(box_to_world), row-major
  double box[16];          // box_to_world, row-major
  double view_row[4];      // row 2 of the view matrix
  int width, height;
  int tf_res, brick;
  int bricks[3];           // brick counts (x, y, z)
  int res[3];              // latent texels
  float dims[3];           // field dims (X, Y, Z)
  float step;              // voxels
  float alpha_scale, early_termination, depth_threshold, iso;
  int iso_steps;
  int shading;             // DVR only (ISO always shades)
  float ka, kd, ks, shininess;
  float iso_rgb[3];
  float inv_box3[9];       // float32 copy of inverse(box)[:3,:3], row-major
  int pad;
};

namespace {

constexpr float SKIP_OFFSET = 0.501f;  // float32(0.5 + eps), eps = 1e-3 (docs/rendering.md §7)

__device__ __forceinline__ float fmul(float a, float b) { return __fmul_rn(a, b); }
__device__ __forceinline__ float fadd(float a, float b) { return __fadd_rn(a, b); }
__device__ __forceinline__ float fsub(float a, float b) { return __fsub_rn(a, b); }

// Kept in shared memory (one slot per thread after the network's area, RAY_BYTES each), with the
// DVR accumulators: read back after every network evaluation instead of occupying registers across it, which is what
// lets the widest networks march with gradients without spilling.
struct Ray {
  float o[3], d[3], inv[3], dw[3];  // normalised origin / direction, 1/d, world direction
  float t0, t1, dt;
  int hit;
  float rgba[4];                    // DVR: the colour and opacity accumulated so far
  float depth;                      // DVR: view depth where the opacity passed the threshold
  float pad[3];
};
static_assert(sizeof(Ray) == 96, "core/backends/cuda_variants.py:RAY_BYTES");

// docs/rendering.md §2-3, in float64 like core/render/cpu_renderer.py:_tile_rays.
__device__ Ray make_ray(const RenderParams& p, int col, int row) {
  Ray r;
  const double nx = 2.0 * (col + 0.5) / p.width - 1.0;
  const double ny = 1.0 - 2.0 * (row + 0.5) / p.height;
  double a[4], b[4];
  for (int i = 0; i < 4; ++i) {
    const double* q = p.inv_pv + 4 * i;
    a[i] = q[0] * nx + q[1] * ny - q[2] + q[3];
    b[i] = q[0] * nx + q[1] * ny + q[2] + q[3];
  }
  double o[3], d[3];
  for (int i = 0; i < 3; ++i) { o[i] = a[i] / a[3]; d[i] = b[i] / b[3] - o[i]; }
  const double tmax = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  for (int i = 0; i < 3; ++i) d[i] /= tmax;
  double ou[3], du[3];
  for (int i = 0; i < 3; ++i) {
    const double* m = p.inv_box + 4 * i;
    ou[i] = m[0] * o[0] + m[1] * o[1] + m[2] * o[2] + m[3];
    du[i] = m[0] * d[0] + m[1] * d[1] + m[2] * d[2];
  }
  double lo = -1.0 / 0.0, hi = 1.0 / 0.0, speed2 = 0.0;
  for (int i = 0; i < 3; ++i) {
    double l, h;
    if (du[i] == 0.0) {
      const bool inside = ou[i] >= 0.0 && ou[i] <= 1.0;
      l = inside ? -1.0 / 0.0 : 1.0 / 0.0;
      h = inside ? 1.0 / 0.0 : -1.0 / 0.0;
    } else {
      const double ta = (0.0 - ou[i]) / du[i], tb = (1.0 - ou[i]) / du[i];
      l = fmin(ta, tb);
      h = fmax(ta, tb);
    }
    lo = fmax(lo, l);
    hi = fmin(hi, h);
    const double s = du[i] * (double)p.dims[i];
    speed2 += s * s;
  }
  const double t0 = fmax(lo, 0.0), t1 = fmin(hi, tmax);
  r.hit = t0 < t1;
  for (int i = 0; i < 3; ++i) {
    r.o[i] = (float)ou[i];
    r.d[i] = (float)du[i];
    r.inv[i] = 1.0f / r.d[i];
    r.dw[i] = (float)d[i];
  }
  r.t0 = (float)t0;
  r.t1 = (float)t1;
  r.dt = (float)(p.step / sqrt(speed2));
  return r;
}

__device__ __forceinline__ float sample_t(const Ray& r, int k) {
  return fadd(r.t0, fmul(fadd((float)k, 0.5f), r.dt));
}
__device__ __forceinline__ float3 at(const Ray& r, float t) {
  return make_float3(fadd(r.o[0], fmul(t, r.d[0])), fadd(r.o[1], fmul(t, r.d[1])), fadd(r.o[2], fmul(t, r.d[2])));
}

// docs/rendering.md §7 with the host's chessboard distances (core/render/cpu_renderer.py:skip_distances).
__device__ void skip_empty(const RenderParams& p, const Ray& r, int& k) {
  if (p.skip == nullptr) return;
  const float bsize = (float)p.brick;
  for (;;) {
    const float t = sample_t(r, k);
    if (!(t < r.t1)) return;
    const float3 u = at(r, t);
    const float uu[3] = {u.x, u.y, u.z};
    int b[3];
    for (int a = 0; a < 3; ++a) {
      const float per = __fdiv_rn(p.dims[a], bsize);
      b[a] = min(max((int)floorf(fmul(uu[a], per)), 0), p.bricks[a] - 1);
    }
    const int reach = p.skip[(b[2] * p.bricks[1] + b[1]) * p.bricks[0] + b[0]];
    if (reach <= 0) return;
    const float rr = (float)(reach - 1);
    float t_exit = 1.0f / 0.0f;
    for (int a = 0; a < 3; ++a) {
      const float lo = __fdiv_rn(fmul(fmaxf(fsub((float)b[a], rr), 0.f), bsize), p.dims[a]);
      const float hi = __fdiv_rn(fminf(fmul(fadd(fadd((float)b[a], rr), 1.f), bsize), p.dims[a]), p.dims[a]);
      const float ta = r.inv[a] > 0.f ? fmul(fsub(hi, r.o[a]), r.inv[a]) : fmul(fsub(lo, r.o[a]), r.inv[a]);
      t_exit = fminf(t_exit, ta);  // fmin semantics: NaN (parallel axis, 0 * inf) is ignored
    }
    const float kn = fminf(ceilf(fsub(__fdiv_rn(fsub(t_exit, r.t0), r.dt), SKIP_OFFSET)), 1e9f);
    k = max(k + 1, (int)kn);
  }
}

// t of the ray's next lattice sample after empty-space skipping; a ray past t1 becomes inactive.
__device__ __forceinline__ float next_sample(const RenderParams& p, const Ray& r, int& k, bool& active) {
  if (!active) return 0.f;
  skip_empty(p, r, k);
  const float t = sample_t(r, k);
  if (!(t < r.t1)) active = false;
  return t;
}

// TF lookup (docs/rendering.md §4) exactly as core/render/wavefront.py:_texel, from float32 tables.
__device__ __forceinline__ float4 tf_lookup(const RenderParams& p, float v) {
  float c = fsub(fmul(v, (float)p.tf_res), 0.5f);
  c = fminf(fmaxf(c, 0.f), (float)(p.tf_res - 1));
  const float i = fminf(floorf(c), (float)(p.tf_res - 2));
  const float f = fsub(c, i);
  const float4 t = __ldg(p.tf + (int)i), s = __ldg(p.tf_slope + (int)i);
  return make_float4(fadd(t.x, fmul(f, s.x)), fadd(t.y, fmul(f, s.y)), fadd(t.z, fmul(f, s.z)), fadd(t.w, fmul(f, s.w)));
}

__device__ __forceinline__ float correct_opacity(float a_ref, float step) {
  float keep = fsub(1.f, a_ref);
  if (step == 0.5f) keep = __fsqrt_rn(keep);
  else if (step != 1.f) keep = powf(keep, step);
  return fsub(1.f, keep);
}

// Blinn-Phong head light (docs/rendering.md §6, core/render/shading.py).
__device__ float3 shade(const RenderParams& p, float3 rgb, float3 gu, const Ray& r) {
  const float* m = p.inv_box3;
  const float g[3] = {gu.x * m[0] + gu.y * m[3] + gu.z * m[6], gu.x * m[1] + gu.y * m[4] + gu.z * m[7],
                      gu.x * m[2] + gu.y * m[5] + gu.z * m[8]};
  const float gn = sqrtf(gu.x * gu.x + gu.y * gu.y + gu.z * gu.z);
  if (!(gn >= 1e-6f)) return rgb;
  const float norm = sqrtf(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
  const float lam = fminf(fabsf(g[0] * r.dw[0] + g[1] * r.dw[1] + g[2] * r.dw[2]) / norm, 1.f);
  const float diff = p.ka + p.kd * lam, spec = p.ks * powf(lam, p.shininess);
  return make_float3(rgb.x * diff + spec, rgb.y * diff + spec, rgb.z * diff + spec);
}

__device__ float view_depth(const RenderParams& p, float3 u) {
  const double uu[3] = {u.x, u.y, u.z};
  double w[3];
  for (int i = 0; i < 3; ++i) {
    const double* m = p.box + 4 * i;
    w[i] = m[0] * uu[0] + m[1] * uu[1] + m[2] * uu[2] + m[3];
  }
  return (float)(-(w[0] * p.view_row[0] + w[1] * p.view_row[1] + w[2] * p.view_row[2] + p.view_row[3]));
}

__device__ __forceinline__ float density(const nv::Warp& w, const RenderParams& p, float3 u) {
  return fminf(fmaxf(nv::network(w, u, p.lat), 0.f), 1.f);
}

// Clamped density and gradient d/du, by the compiled gradient mode. Warp-collective.
__device__ __forceinline__ float density_grad(const nv::Warp& w, const RenderParams& p, float3 u, float3& g) {
  if constexpr (nv::GRAD == 2) {
    const float y = nv::network_adjoint(w, u, p.lat, make_int3(p.res[0], p.res[1], p.res[2]), g);
    return fminf(fmaxf(y, 0.f), 1.f);
  } else {
    const float3 h = make_float3(1.f / p.dims[0], 1.f / p.dims[1], 1.f / p.dims[2]);
    return nv::network_fd(w, u, p.lat, h, g);
  }
}

}  // namespace

extern "C" __global__ void NV_BOUNDS fvsrn_render(const RenderParams p) {
  extern __shared__ uint4 smem_raw[];
  const nv::Warp w = nv::warp_setup((unsigned char*)smem_raw, p.blob, p.affine);
  const unsigned FULL = 0xffffffffu;
  // Warp tile: 8 x 4 pixels; block: NV_WARPS tiles stacked vertically.
  const int warp = threadIdx.x >> 5;
  const int col = blockIdx.x * 8 + (w.lane & 7);
  const int row = (blockIdx.y * NV_WARPS + warp) * 4 + (w.lane >> 3);
  const bool pixel = col < p.width && row < p.height;
  Ray& r = ((Ray*)(w.smem + nv::SMEM_BYTES))[threadIdx.x];
  r = make_ray(p, pixel ? col : 0, pixel ? row : 0);
  bool active = pixel && r.hit;
  int k = 0;
  float4 out = make_float4(0.f, 0.f, 0.f, 0.f);
  float dep = 1.0f / 0.0f;
  const float3 dummy = make_float3(0.5f, 0.5f, 0.5f);

  if constexpr (NV_MODE == 0) {
    for (int i = 0; i < 4; ++i) r.rgba[i] = 0.f;
    r.depth = 1.0f / 0.0f;
    while (__any_sync(FULL, active)) {
      float t = next_sample(p, r, k, active);
      const float3 u = active ? at(r, t) : dummy;
      float v = density(w, p, u);
      bool shaded = false;
      float3 g = make_float3(0.f, 0.f, 0.f);
      if constexpr (nv::GRAD != 0) {
        const bool need = active && p.shading && fminf(fmul(tf_lookup(p, v).w, p.alpha_scale), 1.f) > 0.f;
        if (__any_sync(FULL, need)) {
          density_grad(w, p, need ? u : dummy, g);
          shaded = need;
        }
        // Only v and t cross the gradient's network evaluation: the colour and the position are
        // recomputed from them below, which keeps the widest adjoint networks from spilling.
        nv::pin(v, t);
      }
      if (active) {
        float4 c = tf_lookup(p, v);
        const float a_ref = fminf(fmul(c.w, p.alpha_scale), 1.f);
        if (a_ref > 0.f) {
          if (shaded) {
            const float3 s = shade(p, make_float3(c.x, c.y, c.z), g, r);
            c.x = s.x; c.y = s.y; c.z = s.z;
          }
          const float alpha = correct_opacity(a_ref, p.step);
          const float wgt = (1.f - r.rgba[3]) * alpha;
          r.rgba[0] += wgt * c.x; r.rgba[1] += wgt * c.y; r.rgba[2] += wgt * c.z;
          r.rgba[3] += wgt;
          if (r.rgba[3] >= p.depth_threshold && isinf(r.depth)) r.depth = view_depth(p, at(r, t));
        }
        ++k;
        if (r.rgba[3] >= p.early_termination) active = false;
      }
    }
    out = make_float4(r.rgba[0], r.rgba[1], r.rgba[2], r.rgba[3]);
    dep = r.depth;
  } else {
    // ISO: first lattice sample with v >= iso, then bisection and shading (warp-collective).
    bool hit = false;
    while (__any_sync(FULL, active)) {
      float t = next_sample(p, r, k, active);
      const float3 u = active ? at(r, t) : dummy;
      const float v = density(w, p, u);
      hit = active && v >= p.iso;
      if (active && !hit) ++k;
      if (__any_sync(FULL, hit)) {
        float a = hit ? sample_t(r, k - 1) : 0.f, b = t;
        const bool refine = hit && k > 0;
        for (int s = 0; s < p.iso_steps; ++s) {
          const float m = fmul(0.5f, fadd(a, b));
          const float vm = density(w, p, refine ? at(r, m) : dummy);
          if (refine) { if (vm >= p.iso) b = m; else a = m; }
        }
        const float th = refine ? fmul(0.5f, fadd(a, b)) : b;
        const float3 uh = hit ? at(r, th) : dummy;
        float3 g;
        density_grad(w, p, uh, g);
        if (hit) {
          const float3 s = shade(p, make_float3(p.iso_rgb[0], p.iso_rgb[1], p.iso_rgb[2]), g, r);
          out = make_float4(s.x, s.y, s.z, 1.f);
          dep = view_depth(p, uh);
          active = false;
        }
      }
    }
  }
  if (pixel) {
    const long long i = (long long)row * p.width + col;
    ((float4*)p.rgba)[i] = out;
    p.depth[i] = dep;
  }
}

// Read back by core/backends/nvrtc.py from the PTX (core/backends/cuda_emulator.py from the library): its ctypes mirror must have this size.
extern "C" __constant__ u64 nv_params_size = sizeof(RenderParams);
