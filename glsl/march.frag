/* The ray marcher of docs/rendering.md in a fragment shader, one ray per fragment, the network
 * fused in (fvsrn.glsl): DVR through the transfer function with opacity correction, early
 * termination and empty-space skipping, or the first iso-surface hit refined by bisection, with
 * Blinn-Phong head-light shading on a central-difference gradient. It follows the CUDA marcher
 * (cuda/render.cu) and the CPU reference (core/render/cpu_renderer.py, core/render/wavefront.py) step for step, in
 * float32 (the CPU sets rays up in float64). Outputs: premultiplied RGBA, the view depth (1e30
 * where nothing was reached) and the depth-buffer value of that depth under `frame.proj`. */

const float SKIP_OFFSET = 0.501;  /* float32(0.5 + eps), eps = 1e-3 (docs/rendering.md section 7) */
const float NO_DEPTH = 1e30;
const float INF = 3.0e38;  /* GLSL leaves 1.0 / 0.0 undefined */

struct Ray {
  vec3 o, d, inv, dw;
  float t0, t1, dt;
  bool hit;
};

Ray make_ray()
{
  Ray r;
  vec2 n = 2.0 * (gl_FragCoord.xy + frame.size.zw) / frame.size.xy - 1.0;
  vec4 a = frame.inv_pv * vec4(n, -1.0, 1.0);
  vec4 b = frame.inv_pv * vec4(n, 1.0, 1.0);
  vec3 o = a.xyz / a.w;
  vec3 d = b.xyz / b.w - o;
  float tmax = length(d);
  d /= tmax;
  vec3 ou = (frame.inv_box * vec4(o, 1.0)).xyz;
  vec3 du = (frame.inv_box * vec4(d, 0.0)).xyz;
  float lo = -INF, hi = INF, speed2 = 0.0;
  for (int i = 0; i < 3; ++i) {
    float l, h;
    if (du[i] == 0.0) {
      bool inside = ou[i] >= 0.0 && ou[i] <= 1.0;
      l = inside ? -INF : INF;
      h = inside ? INF : -INF;
    }
    else {
      float ta = (0.0 - ou[i]) / du[i], tb = (1.0 - ou[i]) / du[i];
      l = min(ta, tb);
      h = max(ta, tb);
    }
    lo = max(lo, l);
    hi = min(hi, h);
    float s = du[i] * frame.dims_step[i];
    speed2 += s * s;
  }
  r.t0 = max(lo, 0.0);
  r.t1 = min(hi, tmax);
  r.hit = r.t0 < r.t1;
  r.o = ou;
  r.d = du;
  r.inv = 1.0 / du;
  r.dw = d;
  r.dt = frame.dims_step.w / sqrt(speed2);
  return r;
}

float sample_t(Ray r, int k)
{
  return r.t0 + (float(k) + 0.5) * r.dt;
}

vec3 at(Ray r, float t)
{
  return r.o + t * r.d;
}

/* Jump over bricks the transfer function leaves empty (docs/rendering.md section 7). */
int skip_empty(Ray r, int k)
{
  if (frame.bricks.w == 0) {
    return k;
  }
  float bsize = float(frame.ints.y);
  for (int guard = 0; guard < 4096; ++guard) {
    float t = sample_t(r, k);
    if (!(t < r.t1)) {
      return k;
    }
    vec3 u = at(r, t);
    ivec3 b;
    for (int a = 0; a < 3; ++a) {
      float per = frame.dims_step[a] / bsize;
      b[a] = clamp(int(floor(u[a] * per)), 0, frame.bricks[a] - 1);
    }
    int reach = int(texelFetch(skip, b, 0).r);
    if (reach <= 0) {
      return k;
    }
    float rr = float(reach - 1);
    float t_exit = INF;
    for (int a = 0; a < 3; ++a) {
      float dims = frame.dims_step[a];
      float lo = max(float(b[a]) - rr, 0.0) * bsize / dims;
      float hi = min((float(b[a]) + rr + 1.0) * bsize, dims) / dims;
      float ta = r.inv[a] > 0.0 ? (hi - r.o[a]) * r.inv[a] : (lo - r.o[a]) * r.inv[a];
      if (!isnan(ta)) {
        t_exit = min(t_exit, ta);
      }
    }
    float kn = min(ceil((t_exit - r.t0) / r.dt - SKIP_OFFSET), 1e9);
    k = max(k + 1, int(kn));
  }
  return k;
}

vec4 tf_lookup(float v)
{
  int res = frame.ints.x;
  float c = clamp(v * float(res) - 0.5, 0.0, float(res - 1));
  float i = min(floor(c), float(res - 2));
  float f = c - i;
  vec4 t0 = texelFetch(tf, int(i), 0), t1 = texelFetch(tf, int(i) + 1, 0);
  return t0 + f * (t1 - t0);
}

float correct_opacity(float a_ref, float step)
{
  float keep = 1.0 - a_ref;
  if (step == 0.5) {
    keep = sqrt(keep);
  }
  else if (step != 1.0) {
    keep = pow(keep, step);
  }
  return 1.0 - keep;
}

vec3 shade(vec3 rgb, vec3 gu, Ray r)
{
  vec3 g = gu * mat3(frame.inv_box3);  /* row vector times the matrix: M^-T g_u */
  if (!(length(gu) >= 1e-6)) {
    return rgb;
  }
  float lam = min(abs(dot(g, r.dw)) / length(g), 1.0);
  float diff = frame.material.x + frame.material.y * lam;
  float spec = frame.material.z * pow(lam, frame.material.w);
  return rgb * diff + spec;
}

float view_depth(vec3 u)
{
  vec3 w = (frame.box * vec4(u, 1.0)).xyz;
  return -dot(frame.view_row, vec4(w, 1.0));
}

float window_depth(float d)
{
  if (d >= NO_DEPTH) {
    return 1.0;
  }
  float z = dot(frame.proj_row2, vec4(0.0, 0.0, -d, 1.0));
  float w = dot(frame.proj_row3, vec4(0.0, 0.0, -d, 1.0));
  return clamp(z / w * 0.5 + 0.5, 0.0, 1.0);
}

/* The point the central-difference stencil samples in phase 1..6 (the CPU's "fd" method: one
 * voxel per axis, +h then -h). */
vec3 stencil_point(vec3 u, int phase)
{
  int a = (phase - 1) >> 1;
  vec3 e = vec3(0.0);
  e[a] = ((phase & 1) == 1 ? 1.0 : -1.0) / frame.dims_step[a];
  return u + e;
}

vec3 stencil_gradient(float s[6])
{
  return vec3(s[0] - s[1], s[2] - s[3], s[4] - s[5]) * frame.dims_step.xyz * 0.5;
}

/* One loop with one density() call, whatever the mode: a phase says what the sample is for (a ray
 * step, a bisection step, a gradient stencil point). GPU compilers inline every call site, so
 * this keeps one copy of the network in the shader (compile time is per copy), and on software
 * rasterisers, which stop a fragment after 65535 loop iterations, a ray gets one iteration per
 * network evaluation. */
const int STEP = 0, BISECT = 7;

void main()
{
  Ray r = make_ray();
  vec4 out_rgba = vec4(0.0);
  float dep = NO_DEPTH;
  if (r.hit) {
    int k = 0, phase = STEP, refine = 0;
    vec3 u = vec3(0.0);
    vec4 c = vec4(0.0);
    float a_ref = 0.0, lo = 0.0, hi = 0.0, st[6];
    for (int guard = 0; guard < 10000000; ++guard) {
      vec3 p;
      if (phase == STEP) {
        k = skip_empty(r, k);
        float t = sample_t(r, k);
        if (!(t < r.t1)) {
          break;
        }
        u = at(r, t);
        p = u;
      }
      else if (phase == BISECT) {
        p = at(r, 0.5 * (lo + hi));
      }
      else {
        p = stencil_point(u, phase);
      }
      float v = density(p);
#if NV_MODE == 0
      if (phase == STEP) {
        c = tf_lookup(v);
        a_ref = min(c.w * frame.tf_params.x, 1.0);
        if (!(a_ref > 0.0)) {
          ++k;
          continue;
        }
#  if NV_SHADE
        phase = 1;
        continue;
#  endif
      }
      else {
        st[phase - 1] = v;
        if (phase < 6) {
          ++phase;
          continue;
        }
        phase = STEP;
        c.rgb = shade(c.rgb, stencil_gradient(st), r);
      }
      float alpha = correct_opacity(a_ref, frame.dims_step.w);
      float w = (1.0 - out_rgba.a) * alpha;
      out_rgba.rgb += w * c.rgb;
      out_rgba.a += w;
      if (out_rgba.a >= frame.tf_params.z && dep >= NO_DEPTH) {
        dep = view_depth(u);
      }
      ++k;
      if (out_rgba.a >= frame.tf_params.y) {
        break;
      }
#else
      if (phase == STEP) {
        if (!(v >= frame.tf_params.w)) {
          ++k;
          continue;
        }
        /* the first sample at or above the iso value: refine between it and the one before */
        hi = sample_t(r, k);
        lo = k > 0 ? sample_t(r, k - 1) : hi;
        phase = k > 0 && frame.ints.z > 0 ? BISECT : 1;
      }
      else if (phase == BISECT) {
        if (v >= frame.tf_params.w) {
          hi = 0.5 * (lo + hi);
        }
        else {
          lo = 0.5 * (lo + hi);
        }
        phase = ++refine < frame.ints.z ? BISECT : 1;
      }
      else {
        st[phase - 1] = v;
        if (phase < 6) {
          ++phase;
          continue;
        }
        out_rgba = vec4(shade(frame.iso_rgb.rgb, stencil_gradient(st), r), 1.0);
        dep = view_depth(u);
        break;
      }
      if (phase == 1) {
        /* the hit: midway between the bracket (the sample itself when it is the ray's first) */
        u = at(r, k > 0 ? 0.5 * (lo + hi) : hi);
      }
#endif
    }
  }
  color = out_rgba;
  depth_view = dep;
  depth_window = window_depth(dep);
}
