// The emulated device's scheduler and collectives (see nvemu.hpp). Compiled into every kernel
// variant's shared library together with the kernel source; core/backends/cuda_emulator.py calls
// nvemu_launch_<entry> through ctypes.
//
// One block runs at a time. Its threads are fibers; the scheduler resumes runnable fibers in a
// seeded shuffled order, each until it blocks (barrier, collective) or ends, so a missing
// __syncwarp/__syncthreads shows up as a read of another lane's unwritten (poisoned) data, not
// as luck of the order. When a warp's 32 lanes wait at the same collective it is performed and
// the lanes run again; when nothing can run and some threads have not ended, the launch fails
// with what each warp waits at. Faults (SIGSEGV on the guard pages around shared memory and
// below every fiber stack, SIGILL from the compiler's alignment/bounds traps) end the launch
// with the thread and the instruction's address; the Python side turns that into file:line.
#include <dlfcn.h>
#include <setjmp.h>
#include <signal.h>
#include <sys/mman.h>
#include <ucontext.h>

#include <algorithm>
#include <cstdarg>
#include <cstdio>
#include <functional>
#include <mutex>
#include <random>
#include <string>
#include <vector>

namespace nvemu {

constexpr size_t PAGE = 4096;
constexpr size_t MAX_SMEM = 232448;  // sm_90's largest opt-in dynamic shared memory per block
constexpr size_t SMEM_PAGES = (MAX_SMEM + PAGE - 1) / PAGE;
constexpr size_t STACK_BYTES = 512 * 1024;
constexpr unsigned char POISON = 0xFF;  // a half of 0xFFFF is a NaN no arithmetic produces

// Shared memory: a guard page, the block's shared memory, guard pages after its end.
alignas(4096) unsigned char region[PAGE + SMEM_PAGES * PAGE + PAGE];
unsigned char* const smem_base = region + PAGE;

enum State { RUNNABLE, WAIT_WARP, WAIT_BLOCK, DONE, FAILED };

struct ThreadState {
  ucontext_t ctx;
  dim3 tid;
  int index = 0, warp = 0, lane = 0;
  State state = RUNNABLE;
  int kind = 0, line = 0;
  const char* file = "";
  unsigned mask = 0;
  float fv = 0, fres = 0;
  int iv = 0, src = 0, ires = 0;
  uint32_t a[4] = {}, b[2] = {}, ch[2] = {};
  float c[4] = {};
  unsigned char* stack = nullptr;
};

ThreadState* current = nullptr;

namespace {

struct Launch {
  const char* kernel = "";
  dim3 grid, block, block_id;
  size_t smem = 0;
  std::vector<ThreadState> threads;
  std::function<void()> body;
  ucontext_t main;
  sigjmp_buf fault_jump;
  std::mt19937_64 rng;
  std::string error;
};

Launch* L = nullptr;
std::mutex launch_lock;
const char* const KIND_NAMES[] = {"", "__syncwarp", "__shfl_sync", "__any_sync", "mma.sync (f32)",
                                  "mma.sync (f16)", "__syncthreads"};

std::string where(const ThreadState* t) {
  char buf[160];
  std::snprintf(buf, sizeof buf, "kernel %s, block (%u, %u, %u), thread (%u, %u, %u) [warp %d lane %d]", L->kernel,
                L->block_id.x, L->block_id.y, L->block_id.z, t->tid.x, t->tid.y, t->tid.z, t->warp, t->lane);
  return buf;
}

std::string site(const char* file, int line) {
  const char* slash = std::strrchr(file, '/');
  return std::string(slash ? slash + 1 : file) + ":" + std::to_string(line);
}

[[noreturn]] void fail(const ThreadState* t, const char* fmt, ...) {
  char buf[512];
  va_list ap;
  va_start(ap, fmt);
  std::vsnprintf(buf, sizeof buf, fmt, ap);
  va_end(ap);
  L->error = std::string(buf) + (t ? " (" + where(t) + ")" : std::string());
  if (current != nullptr) {  // on a fiber's stack: back to the scheduler, which ends the launch
    current->state = FAILED;
    swapcontext(&current->ctx, &L->main);
  }
  siglongjmp(L->fault_jump, 2);
}

void yield_to_scheduler() {
  ThreadState* t = current;
  swapcontext(&t->ctx, &L->main);
}

void fiber_main(int index) {
  current = &L->threads[index];
  L->body();
  current->state = DONE;
  swapcontext(&current->ctx, &L->main);
}

void wait_warp(int kind, unsigned mask, int line, const char* file) {
  ThreadState* t = current;
  if (mask != 0xffffffffu)
    fail(t, "%s at %s with a partial mask 0x%08x: every collective here must be warp-wide", KIND_NAMES[kind],
         site(file, line).c_str(), mask);
  t->state = WAIT_WARP;
  t->kind = kind;
  t->line = line;
  t->file = file;
  t->mask = mask;
  yield_to_scheduler();
}

// ---- mma.sync.aligned.m16n8k16 fragments (PTX ISA, "Matrix Fragments for mma.m16n8k16 with
// floating point type"): groupID = lane >> 2, threadID_in_group = lane % 4 ----
inline int a_row(int lane, int i) { return (lane >> 2) + 8 * ((i >> 1) & 1); }
inline int a_col(int lane, int i) { return 2 * (lane & 3) + (i & 1) + 8 * (i >= 4); }
inline int b_row(int lane, int i) { return 2 * (lane & 3) + (i & 1) + 8 * (i >= 2); }
inline int b_col(int lane, int) { return lane >> 2; }
inline int c_row(int lane, int i) { return (lane >> 2) + 8 * (i >= 2); }
inline int c_col(int lane, int i) { return 2 * (lane & 3) + (i & 1); }
inline uint16_t half_of(uint32_t r, int h) { return h ? (uint16_t)(r >> 16) : (uint16_t)(r & 0xffff); }

void perform_mma(ThreadState* lanes, bool f32) {
  float A[16][16], B[16][8], C[16][8];
  for (int l = 0; l < 32; ++l) {
    const ThreadState& t = lanes[l];
    for (int i = 0; i < 8; ++i) A[a_row(l, i)][a_col(l, i)] = h2f(half_of(t.a[i >> 1], i & 1));
    for (int i = 0; i < 4; ++i) B[b_row(l, i)][b_col(l, i)] = h2f(half_of(t.b[i >> 1], i & 1));
    for (int i = 0; i < 4; ++i) C[c_row(l, i)][c_col(l, i)] = f32 ? t.c[i] : h2f(half_of(t.ch[i >> 1], i & 1));
  }
  float D[16][8];
  for (int r = 0; r < 16; ++r)
    for (int n = 0; n < 8; ++n) {
      // Products of two halves are exact in float; the sum runs in float, in k order.
      float s = 0.f;
      for (int k = 0; k < 16; ++k) s += A[r][k] * B[k][n];
      D[r][n] = s + C[r][n];
    }
  for (int l = 0; l < 32; ++l) {
    ThreadState& t = lanes[l];
    if (f32) {
      for (int i = 0; i < 4; ++i) t.c[i] = D[c_row(l, i)][c_col(l, i)];
    } else {
      for (int r = 0; r < 2; ++r)
        t.ch[r] = (uint32_t)f2h(D[c_row(l, 2 * r)][c_col(l, 2 * r)]) |
                  ((uint32_t)f2h(D[c_row(l, 2 * r + 1)][c_col(l, 2 * r + 1)]) << 16);
    }
  }
}

// Performs warp w's collective when all its 32 lanes wait at the same one.
void try_warp(int w) {
  ThreadState* lanes = &L->threads[32 * w];
  for (int l = 0; l < 32; ++l)
    if (lanes[l].state != WAIT_WARP) return;
  const ThreadState& first = lanes[0];
  for (int l = 1; l < 32; ++l)
    if (lanes[l].kind != first.kind || lanes[l].line != first.line || std::strcmp(lanes[l].file, first.file) != 0)
      fail(&lanes[l], "warp %d diverged: lane 0 waits at %s (%s), lane %d at %s (%s)", w,
           KIND_NAMES[first.kind], site(first.file, first.line).c_str(), l, KIND_NAMES[lanes[l].kind],
           site(lanes[l].file, lanes[l].line).c_str());
  switch (first.kind) {
    case SHFL:
      for (int l = 0; l < 32; ++l) lanes[l].fres = lanes[lanes[l].src & 31].fv;
      break;
    case ANY: {
      int any = 0;
      for (int l = 0; l < 32; ++l) any |= lanes[l].iv != 0;
      for (int l = 0; l < 32; ++l) lanes[l].ires = any;
      break;
    }
    case MMA_F32:
    case MMA_F16:
      perform_mma(lanes, first.kind == MMA_F32);
      break;
    default:
      break;
  }
  for (int l = 0; l < 32; ++l) lanes[l].state = RUNNABLE;
}

// Releases the block's barrier when every thread waits at it.
void try_block() {
  const ThreadState* first = nullptr;
  for (const ThreadState& t : L->threads) {
    if (t.state != WAIT_BLOCK) return;
    if (first == nullptr) first = &t;
    if (t.line != first->line || std::strcmp(t.file, first->file) != 0)
      fail(&t, "__syncthreads at %s while thread %d waits at %s", site(t.file, t.line).c_str(), first->index,
           site(first->file, first->line).c_str());
  }
  for (ThreadState& t : L->threads) t.state = RUNNABLE;
}

// Nothing can run: say what the threads wait at (the first warp that cannot go on).
[[noreturn]] void deadlock() {
  int done = 0;
  for (const ThreadState& t : L->threads) done += t.state == DONE;
  for (size_t w = 0; w * 32 < L->threads.size(); ++w) {
    const ThreadState* lanes = &L->threads[32 * w];
    int waiting = 0, ended = 0;
    const ThreadState* example = nullptr;
    for (int l = 0; l < 32; ++l) {
      if (lanes[l].state == WAIT_WARP) {
        ++waiting;
        if (!example) example = &lanes[l];
      }
      ended += lanes[l].state == DONE;
    }
    if (example != nullptr)
      fail(example, "%s at %s reached by %d of 32 lanes of warp %zu (%d had ended): the hardware would hang",
           KIND_NAMES[example->kind], site(example->file, example->line).c_str(), waiting, w, ended);
  }
  for (const ThreadState& t : L->threads)
    if (t.state == WAIT_BLOCK)
      fail(&t, "__syncthreads at %s reached by %zu of %zu threads (%d had ended): the hardware would hang",
           site(t.file, t.line).c_str(), L->threads.size() - done, L->threads.size(), done);
  fail(nullptr, "kernel %s: no thread can run", L->kernel);
}

void run_block() {
  std::memset(smem_base, POISON, ((L->smem + PAGE - 1) / PAGE) * PAGE);  // the rest is guarded
  const unsigned n = L->block.x * L->block.y * L->block.z;
  for (unsigned i = 0; i < n; ++i) {
    ThreadState& t = L->threads[i];
    t.tid = {i % L->block.x, (i / L->block.x) % L->block.y, i / (L->block.x * L->block.y)};
    t.index = (int)i;
    t.warp = (int)(i / 32);
    t.lane = (int)(i % 32);
    t.state = RUNNABLE;
    getcontext(&t.ctx);
    t.ctx.uc_stack.ss_sp = t.stack;
    t.ctx.uc_stack.ss_size = STACK_BYTES;
    t.ctx.uc_link = nullptr;
    makecontext(&t.ctx, (void (*)())fiber_main, 1, (int)i);
  }
  std::vector<int> order(n);
  for (;;) {
    order.clear();
    for (unsigned i = 0; i < n; ++i)
      if (L->threads[i].state == RUNNABLE) order.push_back((int)i);
    if (order.empty()) {
      bool all_done = true;
      for (const ThreadState& t : L->threads) all_done &= t.state == DONE;
      if (all_done) break;
      deadlock();
    }
    std::shuffle(order.begin(), order.end(), L->rng);
    for (int i : order) {
      ThreadState& t = L->threads[i];
      if (t.state != RUNNABLE) continue;
      current = &t;
      swapcontext(&L->main, &t.ctx);
      current = nullptr;
      if (t.state == FAILED) siglongjmp(L->fault_jump, 2);
      if (t.state == WAIT_WARP) try_warp(t.warp);
      if (t.state == WAIT_BLOCK || t.state == DONE) try_block();
    }
  }
  // The hardware gives a block exactly L->smem bytes: the rest of the last page must be untouched.
  const size_t end = ((L->smem + PAGE - 1) / PAGE) * PAGE;
  for (size_t i = L->smem; i < end; ++i)
    if (smem_base[i] != POISON)
      fail(nullptr, "kernel %s, block (%u, %u, %u) wrote shared memory at byte %zu, past the launch's %zu bytes",
           L->kernel, L->block_id.x, L->block_id.y, L->block_id.z, i, L->smem);
}

struct sigaction old_actions[3];
const int SIGNALS[3] = {SIGSEGV, SIGBUS, SIGILL};
char alt_stack[64 * 1024];

void on_fault(int sig, siginfo_t* info, void* uctx) {
  const auto* uc = static_cast<const ucontext_t*>(uctx);
#if defined(__x86_64__)
  const void* pc = (const void*)uc->uc_mcontext.gregs[REG_RIP];
#elif defined(__aarch64__)
  const void* pc = (const void*)uc->uc_mcontext.pc;
#else
  const void* pc = nullptr;
#endif
  Dl_info dl;
  unsigned long offset = 0;
  if (pc != nullptr && dladdr(pc, &dl) && dl.dli_fbase) offset = (unsigned long)((const char*)pc - (const char*)dl.dli_fbase);
  const unsigned char* addr = (const unsigned char*)info->si_addr;
  char what[256];
  if (sig == SIGILL) {
    std::snprintf(what, sizeof what, "misaligned access or out-of-bounds array index (the compiler's trap)");
  } else if (addr >= region && addr < region + sizeof region) {
    const long off = (long)(addr - smem_base);
    std::snprintf(what, sizeof what, "shared memory access at byte %ld, outside the launch's %zu bytes", off, L->smem);
  } else if (current != nullptr && addr >= current->stack - PAGE && addr < current->stack) {
    std::snprintf(what, sizeof what, "stack overflow");
  } else {
    std::snprintf(what, sizeof what, "invalid memory access at %p", (const void*)addr);
  }
  char buf[640];
  std::snprintf(buf, sizeof buf, "%s at pc+0x%lx", what, offset);
  L->error = std::string(buf) + (current ? " (" + where(current) + ")" : std::string());
  siglongjmp(L->fault_jump, 1);
}

void guard(bool on) {
  const size_t used = (L->smem + PAGE - 1) / PAGE;
  mprotect(region, PAGE, on ? PROT_NONE : PROT_READ | PROT_WRITE);
  mprotect(smem_base + used * PAGE, (SMEM_PAGES - used) * PAGE + PAGE, on ? PROT_NONE : PROT_READ | PROT_WRITE);
  if (on) {
    stack_t ss{};
    ss.ss_sp = alt_stack;
    ss.ss_size = sizeof alt_stack;
    sigaltstack(&ss, nullptr);
    struct sigaction sa {};
    sa.sa_sigaction = on_fault;
    sa.sa_flags = SA_SIGINFO | SA_ONSTACK;
    sigemptyset(&sa.sa_mask);
    for (int i = 0; i < 3; ++i) sigaction(SIGNALS[i], &sa, &old_actions[i]);
  } else {
    for (int i = 0; i < 3; ++i) sigaction(SIGNALS[i], &old_actions[i], nullptr);
  }
}

}  // namespace

const dim3& thread_idx() { return current->tid; }
const dim3& block_idx() { return L->block_id; }
const dim3& block_dim() { return L->block; }
const dim3& grid_dim() { return L->grid; }

void syncthreads(int line, const char* file) {
  ThreadState* t = current;
  t->state = WAIT_BLOCK;
  t->line = line;
  t->file = file;
  yield_to_scheduler();
}

void syncwarp(unsigned mask, int line, const char* file) { wait_warp(SYNCWARP, mask, line, file); }

float shfl(unsigned mask, float v, int src, int width, int line, const char* file) {
  if (width != 32) fail(current, "__shfl_sync with width %d at %s: only 32 is emulated", width, site(file, line).c_str());
  current->fv = v;
  current->src = src;
  wait_warp(SHFL, mask, line, file);
  return current->fres;
}

int any(unsigned mask, int pred, int line, const char* file) {
  current->iv = pred;
  wait_warp(ANY, mask, line, file);
  return current->ires;
}

void mma_f32(float (&d)[4], const uint32_t (&a)[4], const uint32_t (&b)[2], int line, const char* file) {
  ThreadState* t = current;
  std::memcpy(t->a, a, sizeof t->a);
  std::memcpy(t->b, b, sizeof t->b);
  std::memcpy(t->c, d, sizeof t->c);
  wait_warp(MMA_F32, 0xffffffffu, line, file);
  std::memcpy(d, current->c, sizeof current->c);
}

void mma_f16(uint32_t (&d)[2], const uint32_t (&a)[4], const uint32_t (&b)[2], int line, const char* file) {
  ThreadState* t = current;
  std::memcpy(t->a, a, sizeof t->a);
  std::memcpy(t->b, b, sizeof t->b);
  std::memcpy(t->ch, d, sizeof t->ch);
  wait_warp(MMA_F16, 0xffffffffu, line, file);
  std::memcpy(d, current->ch, sizeof current->ch);
}

void check_shared_load(const void* p, int bytes, int line, const char* file) {
  const long off = (long)((const unsigned char*)p - smem_base);
  if (off < 0 || off + bytes > (long)L->smem)
    fail(current, "ld.shared of %d bytes at byte %ld, outside the launch's %zu bytes (%s)", bytes, off, L->smem,
         site(file, line).c_str());
  if (off % bytes)
    fail(current, "ld.shared of %d bytes at byte %ld is misaligned (%s)", bytes, off, site(file, line).c_str());
  for (int i = 0; i < bytes; i += 2)
    if (smem_base[off + i] == POISON && smem_base[off + i + 1] == POISON)
      fail(current, "ld.shared at byte %ld reads shared memory no thread wrote in this launch (%s)", off + i,
           site(file, line).c_str());
}

void sincospi(float x, float* s, float* c) {
  const double r = std::remainder((double)x, 2.0);  // exact: x - 2n
  if (r == 0.0 || r == 1.0 || r == -1.0) {  // what the hardware returns exactly
    *s = std::copysign(0.f, (float)r == 0.f ? x : -x);
    *c = r == 0.0 ? 1.f : -1.f;
    return;
  }
  *s = (float)std::sin(M_PI * r);
  *c = (float)std::cos(M_PI * r);
}

float4 tex3d_rgba8(cudaTextureObject_t handle, float x, float y, float z) {
  const Texture* t = (const Texture*)handle;
  if (t == nullptr) fail(current, "tex3D on texture object 0");
  const int size[3] = {t->width, t->height, t->depth};
  const float u[3] = {x, y, z};
  int i0[3], i1[3];
  float w1[3];
  for (int a = 0; a < 3; ++a) {
    // CUDA Programming Guide, "Linear Filtering": x_B = x N - 0.5, alpha = frac(x_B) held in
    // 9-bit fixed point with 8 fractional bits; clamp addressing clamps the texel indices.
    const float xb = u[a] * (float)size[a] - 0.5f;
    const float fl = std::floor(xb);
    w1[a] = std::nearbyint((xb - fl) * 256.f) / 256.f;
    const int i = (int)fl;
    i0[a] = std::min(std::max(i, 0), size[a] - 1);
    i1[a] = std::min(std::max(i + 1, 0), size[a] - 1);
  }
  float out[4] = {0.f, 0.f, 0.f, 0.f};
  for (int corner = 0; corner < 8; ++corner) {
    const int ix = corner & 1 ? i1[0] : i0[0], iy = corner & 2 ? i1[1] : i0[1], iz = corner & 4 ? i1[2] : i0[2];
    const float w = (corner & 1 ? w1[0] : 1.f - w1[0]) * (corner & 2 ? w1[1] : 1.f - w1[1]) *
                    (corner & 4 ? w1[2] : 1.f - w1[2]);
    const unsigned char* texel = t->texels + 4 * (((size_t)iz * t->height + iy) * t->width + ix);
    for (int ch = 0; ch < 4; ++ch) out[ch] += w * (texel[ch] / 255.f);
  }
  return make_float4(out[0], out[1], out[2], out[3]);
}

// Runs `body` as the kernel over the grid. 0, or 1 with the message in `err`.
int launch(const char* kernel, const std::function<void()>& body, dim3 grid, dim3 block, size_t smem,
           unsigned long long seed, char* err, size_t err_len) {
  std::lock_guard<std::mutex> hold(launch_lock);
  Launch launch;
  launch.kernel = kernel;
  launch.grid = grid;
  launch.block = block;
  launch.smem = smem;
  launch.body = body;
  launch.rng.seed(seed);
  L = &launch;
  const unsigned n = block.x * block.y * block.z;
  int rc = 0;
  if (smem > MAX_SMEM || n == 0 || n > 1024 || n % 32) {
    std::snprintf(err, err_len, "kernel %s: launch of %u threads with %zu bytes of shared memory is not possible",
                  kernel, n, smem);
    L = nullptr;
    return 1;
  }
  launch.threads.resize(n);
  for (ThreadState& t : launch.threads) {
    auto* mem = (unsigned char*)mmap(nullptr, STACK_BYTES + PAGE, PROT_READ | PROT_WRITE,
                                     MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    mprotect(mem, PAGE, PROT_NONE);  // overflow guard below the stack
    t.stack = mem + PAGE;
  }
  guard(true);
  if (sigsetjmp(launch.fault_jump, 1) == 0) {
    for (unsigned bz = 0; bz < grid.z; ++bz)
      for (unsigned by = 0; by < grid.y; ++by)
        for (unsigned bx = 0; bx < grid.x; ++bx) {
          launch.block_id = {bx, by, bz};
          run_block();
        }
  } else {
    rc = 1;
    std::snprintf(err, err_len, "%s", launch.error.c_str());
  }
  current = nullptr;
  guard(false);
  for (ThreadState& t : launch.threads) munmap(t.stack - PAGE, STACK_BYTES + PAGE);
  L = nullptr;
  return rc;
}

}  // namespace nvemu

// The kernels' `extern __shared__ uint4 smem_raw[]` is this block's shared memory, between the
// guard pages (an alias into nvemu::region).
asm(".globl smem_raw\n.set smem_raw, _ZN5nvemu6regionE+4096\n");
