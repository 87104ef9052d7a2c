// Test kernels for the emulated device's collectives and textures, through the kernels' own
// helpers (cuda/fvsrn.cuh). The fragment positions are written out here from the PTX ISA tables
// ("Matrix Fragments for mma.m16n8k16 with floating point type"), independently of the runtime.
#include "fvsrn.cuh"

struct FragParams {
  const float* a;      // A, 16 x 16 row-major
  const float* b;      // B, 16 x 8 row-major (k, n)
  const float* c;      // C, 16 x 8 row-major
  float* d;            // D = A B + C
  const float* v;      // 32 values for the shuffle
  const int* src;      // 32 source lanes
  float* shfl;         // 32 shuffle results
  int* any;            // 32 __any_sync results of (lane == pred_lane)
  const cudaTextureObject_t* tex;
  const float* uvw;    // n points (3 floats) for tex3D
  float* texout;       // n float4
  int n;
  int f16acc;          // 0: mma f32, 1: mma f16
  int pred_lane;
  int pad;
};

extern "C" __global__ void fragments(const FragParams p) {
  const int lane = threadIdx.x & 31, g = lane >> 2, t = lane & 3;
  const float* A = p.a;
  const float* B = p.b;
  const float* C = p.c;
  u32 a[4] = {nv::pack_h2(A[g * 16 + 2 * t], A[g * 16 + 2 * t + 1]),
              nv::pack_h2(A[(g + 8) * 16 + 2 * t], A[(g + 8) * 16 + 2 * t + 1]),
              nv::pack_h2(A[g * 16 + 2 * t + 8], A[g * 16 + 2 * t + 9]),
              nv::pack_h2(A[(g + 8) * 16 + 2 * t + 8], A[(g + 8) * 16 + 2 * t + 9])};
  u32 b[2] = {nv::pack_h2(B[(2 * t) * 8 + g], B[(2 * t + 1) * 8 + g]),
              nv::pack_h2(B[(2 * t + 8) * 8 + g], B[(2 * t + 9) * 8 + g])};
  const int r0 = g * 8 + 2 * t, r1 = (g + 8) * 8 + 2 * t;  // C/D: rows g and g + 8, columns 2t, 2t + 1
  if (p.f16acc) {
    u32 d[2] = {nv::pack_h2(C[r0], C[r0 + 1]), nv::pack_h2(C[r1], C[r1 + 1])};
    nv::mma_f16(d, a, b);
    const float2 lo = nv::unpack_h2(d[0]), hi = nv::unpack_h2(d[1]);
    p.d[r0] = lo.x; p.d[r0 + 1] = lo.y; p.d[r1] = hi.x; p.d[r1 + 1] = hi.y;
  } else {
    float d[4] = {C[r0], C[r0 + 1], C[r1], C[r1 + 1]};
    nv::mma_f32(d, a, b);
    p.d[r0] = d[0]; p.d[r0 + 1] = d[1]; p.d[r1] = d[2]; p.d[r1 + 1] = d[3];
  }
  p.shfl[lane] = __shfl_sync(0xffffffffu, p.v[lane], p.src[lane]);
  p.any[lane] = __any_sync(0xffffffffu, lane == p.pred_lane);
  for (int i = lane; i < p.n; i += 32) {
    const float4 q = tex3D<float4>(p.tex[0], p.uvw[3 * i], p.uvw[3 * i + 1], p.uvw[3 * i + 2]);
    p.texout[4 * i] = q.x; p.texout[4 * i + 1] = q.y; p.texout[4 * i + 2] = q.z; p.texout[4 * i + 3] = q.w;
  }
}

extern "C" __constant__ u64 nv_params_size = sizeof(FragParams);
