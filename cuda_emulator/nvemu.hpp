// The CUDA built-ins the kernels in cuda/ use, for compiling those same sources as host C++
// (core/backends/cuda_emulator.py force-includes this header). A launch runs one block at a time;
// every CUDA thread is a fiber (ucontext) that runs until it reaches a barrier, a warp collective
// or its end, so __syncthreads, __syncwarp, __shfl_sync, __any_sync and mma.sync are rendezvous
// of exactly the threads the hardware would group, checked the way hardware would punish a
// mistake (a collective reached by fewer than 32 lanes, a partial mask, lanes at different
// collectives, a barrier some threads never reach). Texture fetches follow the CUDA Programming
// Guide's linear filtering (8-bit fixed-point weights); half conversions round to nearest even;
// mma follows the PTX ISA fragment layouts (docs/cuda.md, "The emulated device").
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline __attribute__((always_inline))
#define __shared__
#define __constant__
#define __launch_bounds__(...)

struct dim3 {
  unsigned x = 1, y = 1, z = 1;
};
struct alignas(8) float2 { float x, y; };
struct float3 { float x, y, z; };
struct alignas(16) float4 { float x, y, z, w; };
struct int3 { int x, y, z; };
struct alignas(16) uint4 { unsigned x, y, z, w; };
typedef unsigned long long cudaTextureObject_t;

inline float2 make_float2(float x, float y) { return {x, y}; }
inline float3 make_float3(float x, float y, float z) { return {x, y, z}; }
inline float4 make_float4(float x, float y, float z, float w) { return {x, y, z, w}; }
inline int3 make_int3(int x, int y, int z) { return {x, y, z}; }
inline int min(int a, int b) { return a < b ? a : b; }
inline int max(int a, int b) { return a > b ? a : b; }
using std::isinf;

namespace nvemu {

// ---- what the running fiber sees (set by the scheduler before every switch into a thread) ----
struct ThreadState;
extern ThreadState* current;
const dim3& thread_idx();
const dim3& block_idx();
const dim3& block_dim();
const dim3& grid_dim();

// ---- collectives: every lane deposits its operands and waits for the other 31 ----
enum Kind { SYNCWARP = 1, SHFL, ANY, MMA_F32, MMA_F16, SYNCTHREADS };
void syncthreads(int line, const char* file);
void syncwarp(unsigned mask, int line, const char* file);
float shfl(unsigned mask, float v, int src, int width, int line, const char* file);
int any(unsigned mask, int pred, int line, const char* file);
void mma_f32(float (&d)[4], const uint32_t (&a)[4], const uint32_t (&b)[2], int line, const char* file);
void mma_f16(uint32_t (&d)[2], const uint32_t (&a)[4], const uint32_t (&b)[2], int line, const char* file);

// ---- shared memory checks the inline-PTX loads make (bounds, alignment, never-written poison) ----
void check_shared_load(const void* p, int bytes, int line, const char* file);

// ---- fp16, round to nearest even, and accurate host versions of the fast intrinsics ----
inline uint16_t f2h(float f) {
  _Float16 h = (_Float16)f;
  uint16_t r;
  std::memcpy(&r, &h, 2);
  return r;
}
inline float h2f(uint16_t r) {
  _Float16 h;
  std::memcpy(&h, &r, 2);
  return (float)h;
}
void sincospi(float x, float* s, float* c);

// ---- textures: uchar4 3D, normalised coordinates, clamp, linear filtering, normalised reads ----
struct Texture {
  int width, height, depth;
  const unsigned char* texels;  // (depth, height, width, 4), x fastest
};
float4 tex3d_rgba8(cudaTextureObject_t handle, float x, float y, float z);

}  // namespace nvemu

#define threadIdx (::nvemu::thread_idx())
#define blockIdx (::nvemu::block_idx())
#define blockDim (::nvemu::block_dim())
#define gridDim (::nvemu::grid_dim())

inline void __syncthreads(int line = __builtin_LINE(), const char* file = __builtin_FILE()) {
  nvemu::syncthreads(line, file);
}
inline void __syncwarp(unsigned mask = 0xffffffffu, int line = __builtin_LINE(), const char* file = __builtin_FILE()) {
  nvemu::syncwarp(mask, line, file);
}
inline float __shfl_sync(unsigned mask, float v, int src, int width = 32, int line = __builtin_LINE(),
                         const char* file = __builtin_FILE()) {
  return nvemu::shfl(mask, v, src, width, line, file);
}
inline int __any_sync(unsigned mask, int pred, int line = __builtin_LINE(), const char* file = __builtin_FILE()) {
  return nvemu::any(mask, pred, line, file);
}

template <class T>
T tex3D(cudaTextureObject_t t, float x, float y, float z);
template <>
inline float4 tex3D<float4>(cudaTextureObject_t t, float x, float y, float z) {
  return nvemu::tex3d_rgba8(t, x, y, z);
}

inline float __sinf(float x) { return std::sin(x); }
inline void __sincosf(float x, float* s, float* c) {
  *s = std::sin(x);
  *c = std::cos(x);
}
inline void sincospif(float x, float* s, float* c) { nvemu::sincospi(x, s, c); }
inline float __fmul_rn(float a, float b) { return a * b; }
inline float __fadd_rn(float a, float b) { return a + b; }
inline float __fsub_rn(float a, float b) { return a - b; }
inline float __fdiv_rn(float a, float b) { return a / b; }
inline float __fsqrt_rn(float a) { return std::sqrt(a); }
template <class T>
inline T __ldg(const T* p) { return *p; }
