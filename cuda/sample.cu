// Point sampling: the network at N positions (decode to a grid, PSNR, gradients on the GPU).
// One thread per sample, warps step through the samples together (the mma is warp-collective).
#include "fvsrn.cuh"

// core/backends/cuda_abi.py:params_struct mirrors this struct (8-byte fields first, no padding holes).
struct SampleParams {
  nv::Latent lat;            // textures, keyframe weight, time input
  const uint4* blob;         // packed weights/biases, nv::BLOB_BYTES
  const float* affine;       // 4*F floats: lo_a, scale_a, lo_b, scale_b
  const float* positions;    // (n, 3) normalised coordinates
  float* density;            // (n,) normalised density, clamped to [0, 1]
  float* gradient;           // (n, 3) d density / du of the unclamped network (GRAD != 0)
  int n;
  int res[3];                // latent texels (Rx, Ry, Rz)
  float fd_h[3];             // central-difference step per axis (GRAD == 1)
  int pad;
};

extern "C" __global__ void NV_BOUNDS fvsrn_sample(const SampleParams p) {
  extern __shared__ uint4 smem_raw[];
  const nv::Warp w = nv::warp_setup((unsigned char*)smem_raw, p.blob, p.affine);
  const int warp = threadIdx.x >> 5;
  for (long long base = ((long long)blockIdx.x * NV_WARPS + warp) * 32; base < p.n;
       base += (long long)gridDim.x * NV_WARPS * 32) {
    const long long i = base + w.lane;
    const bool valid = i < p.n;
    const float3 u = valid ? make_float3(p.positions[3 * i], p.positions[3 * i + 1], p.positions[3 * i + 2])
                           : make_float3(0.5f, 0.5f, 0.5f);
    float y;
    float3 g = make_float3(0.f, 0.f, 0.f);
    if constexpr (nv::GRAD == 2) {
      y = nv::network_adjoint(w, u, p.lat, make_int3(p.res[0], p.res[1], p.res[2]), g);
    } else if constexpr (nv::GRAD == 1) {
      y = nv::network_fd(w, u, p.lat, make_float3(p.fd_h[0], p.fd_h[1], p.fd_h[2]), g);
    } else {
      y = nv::network(w, u, p.lat);
    }
    if (valid) {
      p.density[i] = fminf(fmaxf(y, 0.f), 1.f);
      if constexpr (nv::GRAD != 0) {
        p.gradient[3 * i] = g.x;
        p.gradient[3 * i + 1] = g.y;
        p.gradient[3 * i + 2] = g.z;
      }
    }
  }
}

// Read back by core/backends/nvrtc.py from the PTX (core/backends/cuda_emulator.py from the library): its ctypes mirror must have this size.
extern "C" __constant__ u64 nv_params_size = sizeof(SampleParams);
