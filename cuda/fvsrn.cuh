// fV-SRN evaluated by one warp on 32 samples at once with tensor-core mma.sync tiles
// (docs/model.md is the network's definition; paper sec. 4.1 the scheme).
//
// Every shape is a compile-time constant (set with -D by core/backends/cuda_variants.py), so all loops
// unroll and the hidden state of 32 samples lives in registers, in exactly the layout the next
// layer's mma needs: computing Y^T = X^T W^T with m16n8k16 tiles, the accumulator of output
// n-tiles 2k and 2k+1 *is* the A fragment of input k-tile k (PTX ISA, "Matrix fragments for
// mma.m16n8k16"). Shared memory holds the weights (once per block), one input row per sample
// for the encoding (each thread writes its own sample, the mma reads across samples), and for
// the adjoint gradient the saved activation derivatives.
//
// No CUDA headers are included: half conversions are inline PTX, so NVRTC needs nothing but
// its own built-ins. Every inline-PTX helper also has a host body (#else of __CUDA_ARCH__):
// compiled as host C++ with cuda_emulator/nvemu.hpp, the same kernels run on the emulated device.
#pragma once

#if !defined(NV_CHANNELS) || !defined(NV_HIDDEN) || !defined(NV_LATENT) || !defined(NV_ACT) || \
    !defined(NV_GRAD) || !defined(NV_FP32ACC) || !defined(NV_WARPS)
#error "compile with -DNV_CHANNELS -DNV_HIDDEN -DNV_LATENT -DNV_ACT -DNV_GRAD -DNV_FP32ACC -DNV_WARPS"
#endif

// ptxas's register heuristics: a minimum of one block per SM lets the narrow networks take the
// registers they need (without it a few spill); for wide networks (NV_WIDE, set by the host for
// >= 96 channels) it makes ptxas aim at the 255 cap and spill, so they get plain bounds.
#if defined(NV_WIDE) && NV_WIDE
#define NV_BOUNDS __launch_bounds__(NV_WARPS * 32)
#else
#define NV_BOUNDS __launch_bounds__(NV_WARPS * 32, 1)
#endif

typedef unsigned int u32;
typedef unsigned short u16;
typedef unsigned long long u64;

namespace nv {

constexpr int C = NV_CHANNELS;          // hidden width
constexpr int L = NV_HIDDEN;            // hidden layers (with activation)
constexpr int F = NV_LATENT;            // latent features
constexpr int ACT = NV_ACT;             // 0 snakealt, 1 snake, 2 sine, 3 relu
constexpr int GRAD = NV_GRAD;           // 0 none, 1 central finite differences, 2 adjoint
constexpr bool ACC32 = NV_FP32ACC != 0; // fp32 accumulation in the hidden layers
constexpr int WARPS = NV_WARPS;         // warps per block
constexpr int M = (C - 4) / 2;          // Fourier features
constexpr int IN0 = C + F;              // first layer input width
constexpr int NTEX = F / 4 > 0 ? F / 4 : 1;  // uchar4 textures per keyframe
constexpr bool ADJOINT = GRAD == 2;

static_assert(C % 16 == 0 && C >= 16, "channels must be a multiple of 16");
static_assert(F % 16 == 0, "latent features must be a multiple of 16");
static_assert(L >= 1, "at least one hidden layer");

// ---- shared-memory layout (bytes); core/backends/cuda_variants.py:SmemLayout mirrors it ----
// W_l: C rows of (in_l + 8) halves (8 halves of padding keep the fragment loads conflict-free),
// W_out: 8 rows (row 0 real, 1..7 zero) of C + 8 halves,
// biases: float[L*C + 4] (b_out at L*C), then the latent affine decode float[4][F] and the warps.
__host__ __device__ constexpr int layer_in(int l) { return l == 0 ? IN0 : C; }
__host__ __device__ constexpr u64 off_w(int l) {
  u64 o = 0;
  for (int j = 0; j < l; ++j) o += (u64)C * (layer_in(j) + 8) * 2;
  return o;
}
constexpr u64 OFF_WOUT = off_w(L);
constexpr u64 OFF_BIAS = OFF_WOUT + 8ull * (C + 8) * 2;
constexpr u64 BLOB_BYTES = OFF_BIAS + (u64)(L * C + 4) * 4;
constexpr u64 OFF_AFFINE = BLOB_BYTES;
constexpr u64 AFFINE_BYTES = (u64)(F > 0 ? 4 * F : 4) * 4;
constexpr u64 OFF_WARPS = OFF_AFFINE + AFFINE_BYTES;
constexpr int LDS = IN0 + 8;   // staging row, halves
constexpr int LDG = IN0 + 4;   // adjoint: dy/dv row, floats
constexpr u64 STAGE_BYTES = ADJOINT && 32ull * LDG * 4 > 32ull * LDS * 2 ? 32ull * LDG * 4 : 32ull * LDS * 2;
constexpr u64 SAVE_BYTES = ADJOINT ? (u64)L * C * 64 : 0;
constexpr u64 WARP_BYTES = STAGE_BYTES + SAVE_BYTES;
constexpr u64 SMEM_BYTES = OFF_WARPS + WARPS * WARP_BYTES;
static_assert(BLOB_BYTES % 16 == 0 && OFF_WARPS % 16 == 0 && WARP_BYTES % 16 == 0, "16-byte sections");

// ---- half helpers (inline PTX, no cuda_fp16.h) ----
__device__ __forceinline__ u32 pack_h2(float lo, float hi) {
#if defined(__CUDA_ARCH__)
  u32 r;
  asm("cvt.rn.f16x2.f32 %0, %1, %2;" : "=r"(r) : "f"(hi), "f"(lo));
  return r;
#else
  return (u32)nvemu::f2h(lo) | ((u32)nvemu::f2h(hi) << 16);
#endif
}
__device__ __forceinline__ float2 unpack_h2(u32 r) {
#if defined(__CUDA_ARCH__)
  u16 l, h;
  asm("mov.b32 {%0, %1}, %2;" : "=h"(l), "=h"(h) : "r"(r));
  float a, b;
  asm("cvt.f32.f16 %0, %1;" : "=f"(a) : "h"(l));
  asm("cvt.f32.f16 %0, %1;" : "=f"(b) : "h"(h));
  return make_float2(a, b);
#else
  return make_float2(nvemu::h2f((u16)(r & 0xffffu)), nvemu::h2f((u16)(r >> 16)));
#endif
}
__device__ __forceinline__ float h2f(u16 h) {
#if defined(__CUDA_ARCH__)
  float a;
  asm("cvt.f32.f16 %0, %1;" : "=f"(a) : "h"(h));
  return a;
#else
  return nvemu::h2f(h);
#endif
}

// Weight fragments are read with volatile shared loads: otherwise the compiler merges the
// identical loads of the two m-tile passes and keeps a whole weight matrix in registers. The
// "memory" clobber keeps them after the plain stores that wrote the data (the deltas the
// adjoint overwrites in place are read back through lds32).
__device__ __forceinline__ u32 lds32(const u16* p) {
#if defined(__CUDA_ARCH__)
  u32 r;
  asm volatile("ld.shared.b32 %0, [%1];" : "=r"(r) : "r"((u32)__cvta_generic_to_shared(p)) : "memory");
  return r;
#else
  nvemu::check_shared_load(p, 4, __LINE__, __FILE__);
  return *(const u32*)p;
#endif
}

// Two halves from two addresses packed as (lo, hi): a B fragment taken down a column.
__device__ __forceinline__ u32 lds16x2(const u16* lo, const u16* hi) {
#if defined(__CUDA_ARCH__)
  u16 a, b;
  asm volatile("ld.shared.u16 %0, [%1];" : "=h"(a) : "r"((u32)__cvta_generic_to_shared(lo)) : "memory");
  asm volatile("ld.shared.u16 %0, [%1];" : "=h"(b) : "r"((u32)__cvta_generic_to_shared(hi)) : "memory");
  u32 r;
  asm("mov.b32 %0, {%1, %2};" : "=r"(r) : "h"(a), "h"(b));
  return r;
#else
  nvemu::check_shared_load(lo, 2, __LINE__, __FILE__);
  nvemu::check_shared_load(hi, 2, __LINE__, __FILE__);
  return (u32)*lo | ((u32)*hi << 16);
#endif
}

// D(16x8) += A(16x16) B(16x8), f16 inputs.
__device__ __forceinline__ void mma_f32(float (&d)[4], const u32 (&a)[4], const u32 (&b)[2]) {
#if defined(__CUDA_ARCH__)
  asm("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]));
#else
  nvemu::mma_f32(d, a, b, __LINE__, __FILE__);
#endif
}
__device__ __forceinline__ void mma_f16(u32 (&d)[2], const u32 (&a)[4], const u32 (&b)[2]) {
#if defined(__CUDA_ARCH__)
  asm("mma.sync.aligned.m16n8k16.row.col.f16.f16.f16.f16 {%0,%1}, {%2,%3,%4,%5}, {%6,%7}, {%0,%1};"
      : "+r"(d[0]), "+r"(d[1])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]));
#else
  nvemu::mma_f16(d, a, b, __LINE__, __FILE__);
#endif
}

// Empty asm barriers: the value must be in a register here (the scheduler may not move its
// computation across). Nothing to do on the host.
__device__ __forceinline__ void pin(float& x, float& y) {
#if defined(__CUDA_ARCH__)
  asm volatile("" : "+f"(x), "+f"(y));
#endif
}
__device__ __forceinline__ void pin(float& x, float& y, float& z) {
#if defined(__CUDA_ARCH__)
  asm volatile("" : "+f"(x), "+f"(y), "+f"(z));
#endif
}

// ---- activations (pre-activations are O(1), where __sinf is accurate to ~1e-6) ----
__device__ __forceinline__ float act(float x) {
  if constexpr (ACT == 3) return fmaxf(x, 0.f);
  float s = __sinf(x);
  if constexpr (ACT == 0) return 0.5f * x + s * s;
  if constexpr (ACT == 1) return x + s * s;
  return s;
}
__device__ __forceinline__ float act_d(float x) {
  if constexpr (ACT == 3) return x > 0.f ? 1.f : 0.f;
  float s, c;
  __sincosf(x, &s, &c);
  if constexpr (ACT == 0) return 0.5f + 2.f * s * c;
  if constexpr (ACT == 1) return 1.f + 2.f * s * c;
  return c;
}

// ---- the latent grid: NTEX uchar4 3D textures per keyframe, normalised coordinates ----
struct Latent {
  u64 tex[2][NTEX];  // keyframes a and b
  float wkey;        // weight of keyframe b; 0 reads keyframe a only
  float time;        // the network's t input ("direct" time encoding, else 0)
};

// Affine decode in shared memory: lo_a[F], scale_a[F], lo_b[F], scale_b[F] (scale = hi - lo).
__device__ __forceinline__ float4 latent4(const Latent& lat, const float* aff, int t, float3 u) {
  float4 q = tex3D<float4>((cudaTextureObject_t)lat.tex[0][t], u.x, u.y, u.z);
  const float* lo = aff + 4 * t;
  const float* sc = aff + F + 4 * t;
  float4 z = make_float4(lo[0] + q.x * sc[0], lo[1] + q.y * sc[1], lo[2] + q.z * sc[2], lo[3] + q.w * sc[3]);
  if (lat.wkey != 0.f) {  // uniform across the launch
    float4 r = tex3D<float4>((cudaTextureObject_t)lat.tex[1][t], u.x, u.y, u.z);
    const float* lb = aff + 2 * F + 4 * t;
    const float* sb = aff + 3 * F + 4 * t;
    const float w = lat.wkey, v = 1.f - lat.wkey;
    z.x = v * z.x + w * (lb[0] + r.x * sb[0]);
    z.y = v * z.y + w * (lb[1] + r.y * sb[1]);
    z.z = v * z.z + w * (lb[2] + r.z * sb[2]);
    z.w = v * z.w + w * (lb[3] + r.w * sb[3]);
  }
  return z;
}

// Writes v = [p | t | sin | cos | z] of this lane's sample into its staging row.
__device__ __forceinline__ void encode(u32* row, float3 u, const Latent& lat, const float* aff) {
  row[0] = pack_h2(u.x, u.y);
  row[1] = pack_h2(u.z, lat.time);
  const float p[3] = {u.x, u.y, u.z};
#pragma unroll
  for (int k = 0; k < M; k += 2) {
    float s0, c0, s1, c1;
    // sin(2π f p) = sinpi(2 f p) with f = 2^(k div 3): exact argument, exact range reduction.
    sincospif(2.f * (float)(1 << (k / 3)) * p[k % 3], &s0, &c0);
    sincospif(2.f * (float)(1 << ((k + 1) / 3)) * p[(k + 1) % 3], &s1, &c1);
    row[2 + k / 2] = pack_h2(s0, s1);
    row[2 + M / 2 + k / 2] = pack_h2(c0, c1);
  }
  if constexpr (F > 0) {
#pragma unroll
    for (int t = 0; t < F / 4; ++t) {
      float4 z = latent4(lat, aff, t, u);
      row[C / 2 + 2 * t] = pack_h2(z.x, z.y);
      row[C / 2 + 2 * t + 1] = pack_h2(z.z, z.w);
    }
  }
}

// A fragments of the 32 x K staging matrix (two m-tiles of 16 samples).
template <int K>
__device__ __forceinline__ void load_a(u32 (&a)[2][K / 16][4], const u16* stage, int lane) {
  const int g = lane >> 2, t = lane & 3;
#pragma unroll
  for (int mt = 0; mt < 2; ++mt)
#pragma unroll
    for (int kt = 0; kt < K / 16; ++kt) {
      const u16* r0 = stage + (16 * mt + g) * LDS + 16 * kt + 2 * t;
      const u16* r1 = r0 + 8 * LDS;
      a[mt][kt][0] = *(const u32*)r0;
      a[mt][kt][1] = *(const u32*)r1;
      a[mt][kt][2] = *(const u32*)(r0 + 8);
      a[mt][kt][3] = *(const u32*)(r1 + 8);
    }
}

// One hidden layer: o = act(W a + b) for both m-tiles, result in A layout. With SAVE the
// activation derivatives go to `save` (fragment order, one u32 per lane, conflict-free).
template <int IN, bool SAVE>
__device__ __forceinline__ void dense(const u32 (&a)[2][IN / 16][4], u32 (&o)[2][C / 16][4],
                                      const unsigned char* smem, u64 woff, const float* bias,
                                      u32* save, int lane) {
  const int g = lane >> 2, t = lane & 3;
  constexpr int LDW = IN + 8;
  const u16* W = (const u16*)(smem + woff);
#pragma unroll
  for (int pass = 0; pass < 1; ++pass)
#pragma unroll
  for (int nt = 0; nt < C / 8; ++nt) {
    const float b0 = bias[nt * 8 + 2 * t], b1 = bias[nt * 8 + 2 * t + 1];
    const u16* wrow = W + (nt * 8 + g) * LDW + 2 * t;
    float v[2][4];
    if constexpr (ACC32) {
      float d[2][4];
#pragma unroll
      for (int m = 0; m < 2; ++m) { d[m][0] = b0; d[m][1] = b1; d[m][2] = b0; d[m][3] = b1; }
#pragma unroll
      for (int kt = 0; kt < IN / 16; ++kt) {
        const u32 b[2] = {lds32(wrow + 16 * kt), lds32(wrow + 16 * kt + 8)};
#pragma unroll
        for (int m = 0; m < 2; ++m) mma_f32(d[m], a[pass * 2 + m][kt], b);
      }
#pragma unroll
      for (int m = 0; m < 2; ++m)
#pragma unroll
        for (int j = 0; j < 4; ++j) v[m][j] = d[m][j];
    } else {
      const u32 bb = pack_h2(b0, b1);
      u32 d[2][2];
#pragma unroll
      for (int m = 0; m < 2; ++m) { d[m][0] = bb; d[m][1] = bb; }
#pragma unroll
      for (int kt = 0; kt < IN / 16; ++kt) {
        const u32 b[2] = {lds32(wrow + 16 * kt), lds32(wrow + 16 * kt + 8)};
#pragma unroll
        for (int m = 0; m < 2; ++m) mma_f16(d[m], a[pass * 2 + m][kt], b);
      }
#pragma unroll
      for (int m = 0; m < 2; ++m) {
        const float2 lo = unpack_h2(d[m][0]), hi = unpack_h2(d[m][1]);
        v[m][0] = lo.x; v[m][1] = lo.y; v[m][2] = hi.x; v[m][3] = hi.y;
      }
    }
#pragma unroll
    for (int m = 0; m < 2; ++m) {
      const int mt = pass * 2 + m;
      o[mt][nt >> 1][(nt & 1) * 2 + 0] = pack_h2(act(v[m][0]), act(v[m][1]));
      o[mt][nt >> 1][(nt & 1) * 2 + 1] = pack_h2(act(v[m][2]), act(v[m][3]));
      if constexpr (SAVE) {
        save[((mt * (C / 8) + nt) * 2 + 0) * 32 + lane] = pack_h2(act_d(v[m][0]), act_d(v[m][1]));
        save[((mt * (C / 8) + nt) * 2 + 1) * 32 + lane] = pack_h2(act_d(v[m][2]), act_d(v[m][3]));
      }
    }
  }
}

// Output layer c -> 1 (row 0 of an 8-row tile, fp32 accumulation), returned to each sample's lane.
__device__ __forceinline__ float dense_out(const u32 (&a)[2][C / 16][4], const unsigned char* smem,
                                           const float* bias, int lane) {
  const int g = lane >> 2, t = lane & 3;
  const u16* wrow = (const u16*)(smem + OFF_WOUT) + g * (C + 8) + 2 * t;
  const float bo = bias[L * C];
  float d[2][4] = {{bo, bo, bo, bo}, {bo, bo, bo, bo}};
#pragma unroll
  for (int kt = 0; kt < C / 16; ++kt) {
    const u32 b[2] = {lds32(wrow + 16 * kt), lds32(wrow + 16 * kt + 8)};
    mma_f32(d[0], a[0][kt], b);
    mma_f32(d[1], a[1][kt], b);
  }
  // Column 0 lives in lanes with t == 0: row g in d[.][0], row g + 8 in d[.][2].
  const int r = lane & 15, src = (r & 7) * 4;
  const float v00 = __shfl_sync(0xffffffffu, d[0][0], src);
  const float v01 = __shfl_sync(0xffffffffu, d[0][2], src);
  const float v10 = __shfl_sync(0xffffffffu, d[1][0], src);
  const float v11 = __shfl_sync(0xffffffffu, d[1][2], src);
  return lane < 16 ? (r < 8 ? v00 : v01) : (r < 8 ? v10 : v11);
}

struct Warp {
  const unsigned char* smem;  // block's weights, biases and affine decode
  unsigned char* stage;       // this warp's staging rows
  u32* save;                  // this warp's saved derivatives (adjoint only)
  int lane;
};

// Network output (normalised density, unclamped) of this lane's sample u. Warp-collective:
// all 32 lanes must call it together (idle lanes pass any position inside the box).
template <bool SAVE = false>
__device__ __forceinline__ float network(const Warp& w, float3 u, const Latent& lat) {
  const float* bias = (const float*)(w.smem + OFF_BIAS);
  const float* aff = (const float*)(w.smem + OFF_AFFINE);
  u32* row = (u32*)(w.stage + (u64)w.lane * LDS * 2);
  encode(row, u, lat, aff);
  __syncwarp();
  u32 h0[2][IN0 / 16][4];
  load_a<IN0>(h0, (const u16*)w.stage, w.lane);
  __syncwarp();  // the staging rows are free again
  u32 h[2][C / 16][4];
  dense<IN0, SAVE>(h0, h, w.smem, off_w(0), bias, w.save, w.lane);
#pragma unroll
  for (int l = 1; l < L; ++l) {
    u32 hn[2][C / 16][4];
    dense<C, SAVE>(h, hn, w.smem, off_w(l), bias + l * C, w.save + l * (C / 2) * 32, w.lane);
#pragma unroll
    for (int mt = 0; mt < 2; ++mt)
#pragma unroll
      for (int kt = 0; kt < C / 16; ++kt)
#pragma unroll
        for (int j = 0; j < 4; ++j) h[mt][kt][j] = hn[mt][kt][j];
  }
  return dense_out(h, w.smem, bias, w.lane);
}

// ---- adjoint (back-propagation to the input vector) ----
// The deltas live in the save slots: slot l holds act'(pre_l) in fragment order, which is also
// the order of delta_l = act'(pre_l) * dy/dh_l, so each lane overwrites its own entries in place
// and reads its A fragments back from there (lane-private, no barrier). Keeping the deltas out
// of registers is what lets the wide networks back-propagate without spills.
// Volatile for the same reason as lds32: re-read per n-tile instead of held in registers.
__device__ __forceinline__ void load_delta(u32 (&a)[4], const u32* slot, int mt, int kt, int lane) {
  const u16* base = (const u16*)(slot + (mt * (C / 8) + 2 * kt) * 64 + lane);
  a[0] = lds32(base);
  a[1] = lds32(base + 64);
  a[2] = lds32(base + 128);
  a[3] = lds32(base + 192);
}

// One backward step through layer l: G = delta_l W_l (samples x IN).
// With LAST the result dy/dv goes to the warp's float staging rows, otherwise it becomes
// delta_{l-1} = G * act'(pre_{l-1}) in slot l-1.
template <int IN, bool LAST>
__device__ __forceinline__ void dense_back(const Warp& w, u64 woff, const u32* slot, u32* slot_prev) {
  const int g = w.lane >> 2, t = w.lane & 3;
  // B(k = output channel, n = input channel) = W[k][n]: a column of the row-major W, read as
  // pairs of 16-bit loads (no transposed copy, which would not fit the wide networks' shared memory).
  constexpr int LDW = IN + 8;
  const u16* W = (const u16*)(w.smem + woff);
  float* gout = (float*)w.stage;
#pragma unroll
  for (int nt = 0; nt < IN / 8; ++nt) {
    const u16* wcol = W + nt * 8 + g + 2 * t * LDW;
    float d[2][4] = {{0.f, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, 0.f}};
#pragma unroll
    for (int kt = 0; kt < C / 16; ++kt) {
      const u16* w0 = wcol + 16 * kt * LDW;
      const u32 b[2] = {lds16x2(w0, w0 + LDW), lds16x2(w0 + 8 * LDW, w0 + 9 * LDW)};
#pragma unroll
      for (int mt = 0; mt < 2; ++mt) {
        u32 a[4];
        load_delta(a, slot, mt, kt, w.lane);
        mma_f32(d[mt], a, b);
      }
    }
#pragma unroll
    for (int mt = 0; mt < 2; ++mt) {
      if constexpr (LAST) {
        float* r0 = gout + (16 * mt + g) * LDG + nt * 8 + 2 * t;
        float* r1 = r0 + 8 * LDG;
        r0[0] = d[mt][0]; r0[1] = d[mt][1];
        r1[0] = d[mt][2]; r1[1] = d[mt][3];
      } else {
        u32* e0 = slot_prev + ((mt * (C / 8) + nt) * 2 + 0) * 32 + w.lane;
        u32* e1 = e0 + 32;
        const float2 s0 = unpack_h2(*e0), s1 = unpack_h2(*e1);
        *e0 = pack_h2(d[mt][0] * s0.x, d[mt][1] * s0.y);
        *e1 = pack_h2(d[mt][2] * s1.x, d[mt][3] * s1.y);
      }
    }
  }
}

// d(trilinear latent)/du along one axis for the 4 channels of texture t of keyframe k: exact,
// from two bilinear fetches on the texel-centre planes bracketing u (0 where clamped).
__device__ __forceinline__ float4 latent_axis_d(cudaTextureObject_t tx, float3 u, int axis, int res) {
  const float uc = axis == 0 ? u.x : (axis == 1 ? u.y : u.z);
  const float gc = uc * res - 0.5f;
  if (!(gc > 0.f && gc < res - 1)) return make_float4(0.f, 0.f, 0.f, 0.f);
  const float i0 = fminf(floorf(gc), (float)(res - 2));
  float3 a = u, b = u;
  const float c0 = (i0 + 0.5f) / res, c1 = (i0 + 1.5f) / res;
  if (axis == 0) { a.x = c0; b.x = c1; } else if (axis == 1) { a.y = c0; b.y = c1; } else { a.z = c0; b.z = c1; }
  const float4 qa = tex3D<float4>(tx, a.x, a.y, a.z), qb = tex3D<float4>(tx, b.x, b.y, b.z);
  return make_float4((qb.x - qa.x) * res, (qb.y - qa.y) * res, (qb.z - qa.z) * res, (qb.w - qa.w) * res);
}

// Network output and its gradient d/du by back-propagation (paper sec. 6, "Adjoint").
// res: latent grid texels (Rx, Ry, Rz). Warp-collective like network().
__device__ __forceinline__ float network_adjoint(const Warp& w, float3 u, const Latent& lat, int3 res, float3& grad) {
  const float y = network<true>(w, u, lat);
  const int t = w.lane & 3;
  const u16* wout = (const u16*)(w.smem + OFF_WOUT);
  u32* save_last = w.save + (L - 1) * (C / 2) * 32;
  // delta of the last hidden layer: act'(pre) * w_out, in place
#pragma unroll
  for (int nt = 0; nt < C / 8; ++nt) {
    const float w0 = h2f(wout[nt * 8 + 2 * t]), w1 = h2f(wout[nt * 8 + 2 * t + 1]);
#pragma unroll
    for (int k = 0; k < 4; ++k) {  // (mt, j)
      u32* e = save_last + (((k >> 1) * (C / 8) + nt) * 2 + (k & 1)) * 32 + w.lane;
      const float2 sv = unpack_h2(*e);
      *e = pack_h2(sv.x * w0, sv.y * w1);
    }
  }
#pragma unroll 1
  for (int l = L - 1; l >= 1; --l)
    dense_back<C, false>(w, off_w(l), w.save + l * (C / 2) * 32, w.save + (l - 1) * (C / 2) * 32);
  dense_back<IN0, true>(w, off_w(0), w.save, nullptr);
  __syncwarp();
  // Chain rule through the encoding, in the sample's own lane.
  const float* G = (const float*)w.stage + w.lane * LDG;
  float gr[3] = {G[0], G[1], G[2]};
  float p[3] = {u.x, u.y, u.z};
  // Pin the position here: otherwise the scheduler hoists the feature derivatives (which need
  // only u) into the network evaluation, where their registers make the wide networks spill.
  pin(p[0], p[1], p[2]);
  u = make_float3(p[0], p[1], p[2]);
  // Frequency octaves rolled (three axes each) to bound the registers in flight.
#pragma unroll 1
  for (int j = 0; j < (M + 2) / 3; ++j) {
    const float f2 = 2.f * (float)(1 << j);
#pragma unroll
    for (int a = 0; a < 3; ++a) {
      const int k = 3 * j + a;
      if (k < M) {
        float s, c;
        sincospif(f2 * p[a], &s, &c);
        gr[a] += 3.14159265358979f * f2 * (G[4 + k] * c - G[4 + M + k] * s);
      }
    }
  }
  if constexpr (F > 0) {
    const float* aff = (const float*)(w.smem + OFF_AFFINE);
    const int rr[3] = {res.x, res.y, res.z};
    // Rolled: unrolled, all 6·F/4 fetches would be in flight at once and spill the wide networks.
#pragma unroll 1
    for (int tt = 0; tt < F / 4; ++tt)
#pragma unroll
      for (int axis = 0; axis < 3; ++axis) {
        const float* sc = aff + F + 4 * tt;
        float4 dq = latent_axis_d((cudaTextureObject_t)lat.tex[0][tt], u, axis, rr[axis]);
        float dz[4] = {dq.x * sc[0], dq.y * sc[1], dq.z * sc[2], dq.w * sc[3]};
        if (lat.wkey != 0.f) {
          const float* sb = aff + 3 * F + 4 * tt;
          float4 eb = latent_axis_d((cudaTextureObject_t)lat.tex[1][tt], u, axis, rr[axis]);
          const float wb = lat.wkey, wa = 1.f - lat.wkey;
          dz[0] = wa * dz[0] + wb * eb.x * sb[0];
          dz[1] = wa * dz[1] + wb * eb.y * sb[1];
          dz[2] = wa * dz[2] + wb * eb.z * sb[2];
          dz[3] = wa * dz[3] + wb * eb.w * sb[3];
        }
#pragma unroll
        for (int j = 0; j < 4; ++j) gr[axis] += G[C + 4 * tt + j] * dz[j];
      }
  }
  __syncwarp();  // staging rows free for the next evaluation
  grad = make_float3(gr[0], gr[1], gr[2]);
  return y;
}

// Clamped density and its gradient by central differences of step h (per axis, in u units): seven
// evaluations in a loop that is kept rolled, so the network body exists once in the code.
__device__ __forceinline__ float network_fd(const Warp& w, float3 u, const Latent& lat, float3 h, float3& grad) {
  float y = 0.f, gx = 0.f, gy = 0.f, gz = 0.f;
#pragma unroll 1
  for (int e = 0; e < 7; ++e) {
    const int axis = (e - 1) >> 1;
    const float sgn = (e & 1) ? 1.f : -1.f;
    float3 q = u;
    if (axis == 0) q.x += sgn * h.x;
    if (axis == 1) q.y += sgn * h.y;
    if (axis == 2) q.z += sgn * h.z;
    const float r = fminf(fmaxf(network(w, q, lat), 0.f), 1.f);  // of the clamped field, as on the CPU
    if (e == 0) y = r;
    if (axis == 0) gx += sgn * r;
    if (axis == 1) gy += sgn * r;
    if (axis == 2) gz += sgn * r;
  }
  grad = make_float3(gx / (2.f * h.x), gy / (2.f * h.y), gz / (2.f * h.z));
  return y;
}

// Copies the packed weights (global, BLOB_BYTES) and the affine decode into shared memory and
// returns this warp's view. Block-collective (ends with __syncthreads).
__device__ __forceinline__ Warp warp_setup(unsigned char* smem, const uint4* blob, const float* affine) {
  for (u64 i = threadIdx.x; i < BLOB_BYTES / 16; i += blockDim.x) ((uint4*)smem)[i] = blob[i];
  for (int i = threadIdx.x; i < 4 * F; i += blockDim.x) ((float*)(smem + OFF_AFFINE))[i] = affine[i];
  __syncthreads();
  const int warp = threadIdx.x >> 5;
  Warp w;
  w.smem = smem;
  w.stage = smem + OFF_WARPS + warp * WARP_BYTES;
  w.save = (u32*)(w.stage + STAGE_BYTES);
  w.lane = threadIdx.x & 31;
  return w;
}

}  // namespace nv

// Read back by core/backends/nvrtc.py from the PTX (core/backends/cuda_emulator.py from the library) to check that its layout mirror agrees.
extern "C" __constant__ u64 nv_layout[4] = {nv::BLOB_BYTES, nv::OFF_AFFINE, nv::WARP_BYTES, nv::SMEM_BYTES};
