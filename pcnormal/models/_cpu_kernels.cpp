// CPU kernels of pcnormal's fast path (built on first use by torch.utils.cpp_extension.load_inline;
// see pcnormal/models/kernels.py). Plain C++ loops written so that gcc vectorises them over a fixed
// lane width of 16 floats (one AVX-512 register); no intrinsics, so the file builds on any x86/ARM.
//
// 1. Selective scan (Mamba, spec section 4), channels-last, fp32, without the D·u skip term:
//      h_t = exp(dt_t ⊙ A) ⊙ h_{t-1} + (dt_t u_t) B_t,   y_t = h_t · C_t
//    u, dt: (B, L, D); A: (D, N); Bm, Cm: (B, L, N). Vectorised over 16 channels d, looping over
//    the N states, so no horizontal sums are needed in the forward pass. The backward pass
//    recomputes a 16-channel block's states (L·N·16 floats, in L2) and runs the adjoint recurrence.
// 2. In-patch kNN: for each point of each patch its k nearest points (squared Euclidean distance,
//    the point itself first, then nearest-first, ties by index), int64 (B, N, k).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr int W = 16;  // lane width: d-channels per block

// exp(x) for x <= ~88 (Cephes exp2f polynomial, relative error ~2e-7); vectorisable.
static inline float fexp(float x) {
  x = x < -87.0f ? -87.0f : x;
  x = x > 88.0f ? 88.0f : x;
  float t = x * 1.4426950408889634f;
  float fi = std::nearbyint(t);
  float f = t - fi;
  float p = 1.535336188319500e-4f;
  p = p * f + 1.339887440266574e-3f;
  p = p * f + 9.618437357674640e-3f;
  p = p * f + 5.550332471162809e-2f;
  p = p * f + 2.402264791363012e-1f;
  p = p * f + 6.931472028550421e-1f;
  p = p * f + 1.0f;
  int32_t e = (static_cast<int32_t>(fi) + 127) << 23;
  float s;
  std::memcpy(&s, &e, sizeof(float));
  return p * s;
}

void check_scan_args(const at::Tensor& u, const at::Tensor& dt, const at::Tensor& A,
                     const at::Tensor& Bm, const at::Tensor& Cm) {
  TORCH_CHECK(u.dim() == 3 && dt.sizes() == u.sizes(), "scan: u and dt must be (B, L, D)");
  TORCH_CHECK(A.dim() == 2 && A.size(0) == u.size(2), "scan: A must be (D, N)");
  TORCH_CHECK(Bm.dim() == 3 && Bm.size(0) == u.size(0) && Bm.size(1) == u.size(1) &&
                  Bm.size(2) == A.size(1) && Cm.sizes() == Bm.sizes(),
              "scan: B and C must be (B, L, N)");
  TORCH_CHECK(u.size(2) % W == 0, "scan: D must be a multiple of 16");
  TORCH_CHECK(A.size(1) <= 64, "scan: N must be <= 64");
  for (const at::Tensor* t : {&u, &dt, &A, &Bm, &Cm}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->is_contiguous() && t->device().is_cpu(),
                "scan: tensors must be contiguous fp32 on the CPU");
  }
}

}  // namespace

at::Tensor scan_fwd(at::Tensor u, at::Tensor dt, at::Tensor A, at::Tensor Bm, at::Tensor Cm) {
  check_scan_args(u, dt, A, Bm, Cm);
  const int64_t nb = u.size(0), L = u.size(1), D = u.size(2), N = A.size(1);
  const int64_t nblk = D / W;
  at::Tensor At = A.t().contiguous();  // (N, D)
  at::Tensor y = at::empty_like(u);
  const float* pu = u.data_ptr<float>();
  const float* pdt = dt.data_ptr<float>();
  const float* pA = At.data_ptr<float>();
  const float* pB = Bm.data_ptr<float>();
  const float* pC = Cm.data_ptr<float>();
  float* py = y.data_ptr<float>();
  at::parallel_for(0, nb * nblk, 1, [&](int64_t begin, int64_t end) {
    alignas(64) float h[64][W];
    alignas(64) float a[64][W];
    for (int64_t job = begin; job < end; ++job) {
      const int64_t b = job / nblk, d0 = (job % nblk) * W;
      for (int64_t n = 0; n < N; ++n) {
        for (int l = 0; l < W; ++l) {
          h[n][l] = 0.0f;
          a[n][l] = pA[n * D + d0 + l];
        }
      }
      for (int64_t t = 0; t < L; ++t) {
        const int64_t o = (b * L + t) * D + d0;
        const float* Bt = pB + (b * L + t) * N;
        const float* Ct = pC + (b * L + t) * N;
        alignas(64) float dtv[W], duv[W], yv[W];
        for (int l = 0; l < W; ++l) {
          dtv[l] = pdt[o + l];
          duv[l] = pdt[o + l] * pu[o + l];
          yv[l] = 0.0f;
        }
        for (int64_t n = 0; n < N; ++n) {
          const float bn = Bt[n], cn = Ct[n];
#pragma omp simd
          for (int l = 0; l < W; ++l) {
            float hv = fexp(dtv[l] * a[n][l]) * h[n][l] + duv[l] * bn;
            h[n][l] = hv;
            yv[l] += hv * cn;
          }
        }
        for (int l = 0; l < W; ++l) py[o + l] = yv[l];
      }
    }
  });
  return y;
}

// Returns (du, ddt, dA, dB, dC) for y = scan(u, dt, A, B, C) and the gradient dy.
std::vector<at::Tensor> scan_bwd(at::Tensor u, at::Tensor dt, at::Tensor A, at::Tensor Bm,
                                 at::Tensor Cm, at::Tensor dy) {
  check_scan_args(u, dt, A, Bm, Cm);
  dy = dy.contiguous().to(at::kFloat);
  const int64_t nb = u.size(0), L = u.size(1), D = u.size(2), N = A.size(1);
  const int64_t nblk = D / W;
  at::Tensor At = A.t().contiguous();  // (N, D)
  at::Tensor du = at::empty_like(u), ddt = at::empty_like(u);
  at::Tensor dB = at::empty_like(Bm), dC = at::empty_like(Cm);
  const int nthreads = at::get_num_threads();
  at::Tensor dA_parts = at::zeros({nthreads, N, D}, u.options());
  const float* pu = u.data_ptr<float>();
  const float* pdt = dt.data_ptr<float>();
  const float* pA = At.data_ptr<float>();
  const float* pB = Bm.data_ptr<float>();
  const float* pC = Cm.data_ptr<float>();
  const float* pdy = dy.data_ptr<float>();
  float* pdu = du.data_ptr<float>();
  float* pddt = ddt.data_ptr<float>();
  float* pdB = dB.data_ptr<float>();
  float* pdC = dC.data_ptr<float>();
  float* pdA = dA_parts.data_ptr<float>();
  at::parallel_for(0, nb, 1, [&](int64_t begin, int64_t end) {
    const int tid = at::get_thread_num();
    float* dAacc = pdA + static_cast<int64_t>(tid) * N * D;  // (N, D) of this thread
    std::vector<float> hs_buf(L * N * W), dAs_buf(L * N * W);
    std::vector<float> dBacc(L * N * W), dCacc(L * N * W);
    alignas(64) float a[64][W], g[64][W];
    for (int64_t b = begin; b < end; ++b) {
      std::fill(dBacc.begin(), dBacc.end(), 0.0f);
      std::fill(dCacc.begin(), dCacc.end(), 0.0f);
      for (int64_t blk = 0; blk < nblk; ++blk) {
        const int64_t d0 = blk * W;
        for (int64_t n = 0; n < N; ++n)
          for (int l = 0; l < W; ++l) a[n][l] = pA[n * D + d0 + l];
        // forward recompute: states h_t and decays exp(dt_t A)
        {
          alignas(64) float h[64][W];
          for (int64_t n = 0; n < N; ++n)
            for (int l = 0; l < W; ++l) h[n][l] = 0.0f;
          for (int64_t t = 0; t < L; ++t) {
            const int64_t o = (b * L + t) * D + d0;
            const float* Bt = pB + (b * L + t) * N;
            alignas(64) float dtv[W], duv[W];
            for (int l = 0; l < W; ++l) {
              dtv[l] = pdt[o + l];
              duv[l] = pdt[o + l] * pu[o + l];
            }
            float* hs = hs_buf.data() + t * N * W;
            float* das = dAs_buf.data() + t * N * W;
            for (int64_t n = 0; n < N; ++n) {
              const float bn = Bt[n];
#pragma omp simd
              for (int l = 0; l < W; ++l) {
                float e = fexp(dtv[l] * a[n][l]);
                float hv = e * h[n][l] + duv[l] * bn;
                h[n][l] = hv;
                hs[n * W + l] = hv;
                das[n * W + l] = e;
              }
            }
          }
        }
        // reverse (adjoint) recurrence
        for (int64_t n = 0; n < N; ++n)
          for (int l = 0; l < W; ++l) g[n][l] = 0.0f;  // holds dA_{t+1} ⊙ g_{t+1}
        for (int64_t t = L - 1; t >= 0; --t) {
          const int64_t o = (b * L + t) * D + d0;
          const float* Bt = pB + (b * L + t) * N;
          const float* Ct = pC + (b * L + t) * N;
          alignas(64) float dyv[W], dtv[W], uv[W], duv[W], acc_ddu[W], acc_ddt[W];
          for (int l = 0; l < W; ++l) {
            dyv[l] = pdy[o + l];
            dtv[l] = pdt[o + l];
            uv[l] = pu[o + l];
            duv[l] = dtv[l] * uv[l];
            acc_ddu[l] = 0.0f;
            acc_ddt[l] = 0.0f;
          }
          const float* hs = hs_buf.data() + t * N * W;
          const float* hp = t > 0 ? hs_buf.data() + (t - 1) * N * W : nullptr;
          const float* das = dAs_buf.data() + t * N * W;
          float* dBa = dBacc.data() + t * N * W;
          float* dCa = dCacc.data() + t * N * W;
          for (int64_t n = 0; n < N; ++n) {
            const float bn = Bt[n], cn = Ct[n];
            float* dAn = dAacc + n * D + d0;
#pragma omp simd
            for (int l = 0; l < W; ++l) {
              float gv = dyv[l] * cn + g[n][l];
              dCa[n * W + l] += dyv[l] * hs[n * W + l];
              dBa[n * W + l] += gv * duv[l];
              acc_ddu[l] += gv * bn;
              float hprev = hp ? hp[n * W + l] : 0.0f;
              float s = gv * hprev * das[n * W + l];
              acc_ddt[l] += s * a[n][l];
              dAn[l] += s * dtv[l];
              g[n][l] = das[n * W + l] * gv;
            }
          }
          for (int l = 0; l < W; ++l) {
            pddt[o + l] = acc_ddt[l] + acc_ddu[l] * uv[l];
            pdu[o + l] = acc_ddu[l] * dtv[l];
          }
        }
      }
      for (int64_t t = 0; t < L; ++t) {
        for (int64_t n = 0; n < N; ++n) {
          float sb = 0.0f, sc = 0.0f;
          const float* pb = dBacc.data() + (t * N + n) * W;
          const float* pc = dCacc.data() + (t * N + n) * W;
          for (int l = 0; l < W; ++l) {
            sb += pb[l];
            sc += pc[l];
          }
          pdB[(b * L + t) * N + n] = sb;
          pdC[(b * L + t) * N + n] = sc;
        }
      }
    }
  });
  at::Tensor dA = dA_parts.sum(0).t().contiguous();  // (D, N)
  return {du, ddt, dA, dB, dC};
}

// k nearest points of every point in its patch: pos (B, N, 3) fp32 → int64 (B, N, k).
// Exact. The points are sorted by x once per patch; each query scans outward from its own place in
// that order and stops on a side once (x_j − x_i)² exceeds the current k-th best distance, so only a
// slab of width ~2·r_k is visited. Candidates are ranked by (distance, index); the query itself
// (distance −1) comes first.
at::Tensor knn_patch(at::Tensor pos, int64_t k) {
  TORCH_CHECK(pos.dim() == 3 && pos.size(2) == 3, "knn: pos must be (B, N, 3)");
  pos = pos.contiguous().to(at::kFloat);
  const int64_t nb = pos.size(0), n = pos.size(1);
  TORCH_CHECK(k >= 1 && k <= n, "knn: need 1 <= k <= N");
  at::Tensor out = at::empty({nb, n, k}, pos.options().dtype(at::kLong));
  const float* pp = pos.data_ptr<float>();
  int64_t* po = out.data_ptr<int64_t>();
  at::parallel_for(0, nb, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> xs(n), ys(n), zs(n);
    std::vector<int64_t> order(n), rank(n);
    std::vector<float> best_d(k + 1);
    std::vector<int64_t> best_i(k + 1);
    for (int64_t b = begin; b < end; ++b) {
      const float* p = pp + b * n * 3;
      for (int64_t j = 0; j < n; ++j) order[j] = j;
      std::sort(order.begin(), order.end(), [&](int64_t a, int64_t c) {
        const float xa = p[3 * a], xc = p[3 * c];
        return xa < xc || (xa == xc && a < c);
      });
      for (int64_t s = 0; s < n; ++s) {  // sorted copies: xs[s] is the s-th smallest x
        const int64_t j = order[s];
        xs[s] = p[3 * j];
        ys[s] = p[3 * j + 1];
        zs[s] = p[3 * j + 2];
        rank[j] = s;
      }
      for (int64_t i = 0; i < n; ++i) {
        const int64_t si = rank[i];
        const float xi = xs[si], yi = ys[si], zi = zs[si];
        int64_t cnt = 0;
        auto insert = [&](float v, int64_t j) {
          if (cnt == k) {
            const float bd = best_d[k - 1];
            if (v > bd || (v == bd && j > best_i[k - 1])) return;
          }
          int64_t q = cnt < k ? cnt : k - 1;
          while (q > 0 && (v < best_d[q - 1] || (v == best_d[q - 1] && j < best_i[q - 1]))) {
            best_d[q] = best_d[q - 1];
            best_i[q] = best_i[q - 1];
            --q;
          }
          best_d[q] = v;
          best_i[q] = j;
          if (cnt < k) ++cnt;
        };
        insert(-1.0f, i);
        int64_t lo = si - 1, hi = si + 1;
        bool lo_ok = lo >= 0, hi_ok = hi < n;
        while (lo_ok || hi_ok) {
          const float thr = cnt == k ? best_d[k - 1] : INFINITY;
          if (hi_ok) {
            const float dx = xs[hi] - xi;
            if (cnt == k && dx * dx > thr) {
              hi_ok = false;
            } else {
              const float dy = ys[hi] - yi, dz = zs[hi] - zi;
              insert(dx * dx + dy * dy + dz * dz, order[hi]);
              ++hi;
              hi_ok = hi < n;
            }
          }
          const float thr2 = cnt == k ? best_d[k - 1] : INFINITY;
          if (lo_ok) {
            const float dx = xs[lo] - xi;
            if (cnt == k && dx * dx > thr2) {
              lo_ok = false;
            } else {
              const float dy = ys[lo] - yi, dz = zs[lo] - zi;
              insert(dx * dx + dy * dy + dz * dz, order[lo]);
              --lo;
              lo_ok = lo >= 0;
            }
          }
        }
        int64_t* o = po + (b * n + i) * k;
        for (int64_t q = 0; q < k; ++q) o[q] = best_i[q];
      }
    }
  });
  return out;
}

// ------------------------------------------------------------------------------------------------
// Training-mode BatchNorm over the rows of a channels-last (R, C) tensor, optionally fused with a
// ReLU: y = relu((x − mean)·invstd·w + b), batch statistics (biased variance). fp32 or bf16 storage,
// fp32 arithmetic (statistics in double). The backward recomputes x̂ and the ReLU mask from x.
// ------------------------------------------------------------------------------------------------
namespace {

static inline float bf16_to_f(uint16_t u) {
  uint32_t v = static_cast<uint32_t>(u) << 16;
  float f;
  std::memcpy(&f, &v, sizeof(float));
  return f;
}

static inline uint16_t f_to_bf16(float f) {
  uint32_t v;
  std::memcpy(&v, &f, sizeof(float));
  v += 0x7FFFu + ((v >> 16) & 1u);  // round to nearest even (finite values)
  return static_cast<uint16_t>(v >> 16);
}

template <typename T> struct IO;
template <> struct IO<float> {
  static inline float ld(const float* p, int64_t i) { return p[i]; }
  static inline void st(float* p, int64_t i, float v) { p[i] = v; }
};
template <> struct IO<uint16_t> {
  static inline float ld(const uint16_t* p, int64_t i) { return bf16_to_f(p[i]); }
  static inline void st(uint16_t* p, int64_t i, float v) { p[i] = f_to_bf16(v); }
};

// The flat (R·C) data is walked in "periods" of P = C·16/gcd(C, 16) values (whole rows, a multiple
// of 16 lanes), so that small C (12, 24, 60) vectorises as well as C = 128: per-channel constants
// and accumulators are laid out over a period and folded back to C at the end.
constexpr int64_t CHUNK_PERIODS = 64;

inline int64_t period_of(int64_t C) {
  int64_t a = C, b = 16;
  while (b) { const int64_t t = a % b; a = b; b = t; }
  return C * (16 / a);
}

inline std::vector<float> tile(const std::vector<float>& v, int64_t C, int64_t P) {
  std::vector<float> out(P);
  for (int64_t i = 0; i < P; ++i) out[i] = v[i % C];
  return out;
}

template <typename T>
void bn_stats(const T* x, int64_t R, int64_t C, double* sum, double* sq) {
  const int64_t P = period_of(C), total = R * C, np = total / P;
  const int64_t nchunk = (np + CHUNK_PERIODS - 1) / CHUNK_PERIODS;
  const int nt = at::get_num_threads();
  std::vector<double> ps(static_cast<size_t>(nt) * P * 2, 0.0);
  at::parallel_for(0, nchunk, 1, [&](int64_t c0, int64_t c1) {
    double* s = ps.data() + static_cast<size_t>(at::get_thread_num()) * P * 2;
    double* q = s + P;
    std::vector<float> fs(P), fq(P);
    for (int64_t ch = c0; ch < c1; ++ch) {
      const int64_t p0 = ch * CHUNK_PERIODS, p1 = std::min(np, p0 + CHUNK_PERIODS);
      std::fill(fs.begin(), fs.end(), 0.0f);
      std::fill(fq.begin(), fq.end(), 0.0f);
      float* fsp = fs.data();
      float* fqp = fq.data();
      for (int64_t p = p0; p < p1; ++p) {
        const T* xp = x + p * P;
#pragma omp simd
        for (int64_t i = 0; i < P; ++i) {
          const float v = IO<T>::ld(xp, i);
          fsp[i] += v;
          fqp[i] += v * v;
        }
      }
      for (int64_t i = 0; i < P; ++i) {
        s[i] += fs[i];
        q[i] += fq[i];
      }
    }
  });
  for (int64_t c = 0; c < C; ++c) sum[c] = sq[c] = 0.0;
  for (int t = 0; t < nt; ++t)
    for (int64_t i = 0; i < P; ++i) {
      sum[i % C] += ps[(static_cast<size_t>(t) * 2) * P + i];
      sq[i % C] += ps[(static_cast<size_t>(t) * 2 + 1) * P + i];
    }
  for (int64_t i = np * P; i < total; ++i) {  // tail rows
    const double v = IO<T>::ld(x, i);
    sum[i % C] += v;
    sq[i % C] += v * v;
  }
}

template <typename T, bool relu>
void bn_apply_t(const T* x, T* y, int64_t R, int64_t C, const std::vector<float>& scv,
                const std::vector<float>& shv) {
  const int64_t P = period_of(C), total = R * C, np = total / P;
  const std::vector<float> sct = tile(scv, C, P), sht = tile(shv, C, P);
  const float* sc = sct.data();
  const float* sh = sht.data();
  at::parallel_for(0, np, CHUNK_PERIODS, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const T* xp = x + p * P;
      T* yp = y + p * P;
#pragma omp simd
      for (int64_t i = 0; i < P; ++i) {
        float v = IO<T>::ld(xp, i) * sc[i] + sh[i];
        if (relu) v = v > 0.0f ? v : 0.0f;
        IO<T>::st(yp, i, v);
      }
    }
  });
  for (int64_t i = np * P; i < total; ++i) {
    float v = IO<T>::ld(x, i) * sc[i % C] + sh[i % C];
    if (relu) v = v > 0.0f ? v : 0.0f;
    IO<T>::st(y, i, v);
  }
}

template <typename T, bool relu>
void bn_bwd_t(const T* x, const T* dy, T* dx, int64_t R, int64_t C, const float* mean,
              const float* invstd, const float* w, const float* b, float* dw, float* db) {
  const int64_t P = period_of(C), total = R * C, np = total / P;
  const int64_t nchunk = (np + CHUNK_PERIODS - 1) / CHUNK_PERIODS;
  const int nt = at::get_num_threads();
  std::vector<double> ps(static_cast<size_t>(nt) * P * 2, 0.0);
  std::vector<float> scv(C), shv(C), mv(C);
  for (int64_t c = 0; c < C; ++c) {  // y = x·sc + sh
    scv[c] = invstd[c] * w[c];
    shv[c] = b[c] - mean[c] * scv[c];
    mv[c] = mean[c];
  }
  const std::vector<float> sct = tile(scv, C, P), sht = tile(shv, C, P), mt = tile(mv, C, P);
  const float* sc = sct.data();
  const float* sh = sht.data();
  const float* mp = mt.data();
  // pass 1: Σ g and Σ g·(x − mean) per channel (g = dy masked by the ReLU)
  at::parallel_for(0, nchunk, 1, [&](int64_t c0, int64_t c1) {
    double* sg = ps.data() + static_cast<size_t>(at::get_thread_num()) * P * 2;
    double* sgx = sg + P;
    std::vector<float> fg(P), fgx(P);
    for (int64_t ch = c0; ch < c1; ++ch) {
      const int64_t p0 = ch * CHUNK_PERIODS, p1 = std::min(np, p0 + CHUNK_PERIODS);
      std::fill(fg.begin(), fg.end(), 0.0f);
      std::fill(fgx.begin(), fgx.end(), 0.0f);
      float* fgp = fg.data();
      float* fxp = fgx.data();
      for (int64_t p = p0; p < p1; ++p) {
        const T* xp = x + p * P;
        const T* gp = dy + p * P;
#pragma omp simd
        for (int64_t i = 0; i < P; ++i) {
          const float xv = IO<T>::ld(xp, i);
          float g = IO<T>::ld(gp, i);
          if (relu) g = (xv * sc[i] + sh[i]) > 0.0f ? g : 0.0f;
          fgp[i] += g;
          fxp[i] += g * (xv - mp[i]);
        }
      }
      for (int64_t i = 0; i < P; ++i) {
        sg[i] += fg[i];
        sgx[i] += fgx[i];
      }
    }
  });
  std::vector<double> a(C, 0.0), q(C, 0.0);
  for (int t = 0; t < nt; ++t)
    for (int64_t i = 0; i < P; ++i) {
      a[i % C] += ps[(static_cast<size_t>(t) * 2) * P + i];
      q[i % C] += ps[(static_cast<size_t>(t) * 2 + 1) * P + i];
    }
  for (int64_t i = np * P; i < total; ++i) {
    const int64_t c = i % C;
    const float xv = IO<T>::ld(x, i);
    float g = IO<T>::ld(dy, i);
    if (relu) g = (xv * scv[c] + shv[c]) > 0.0f ? g : 0.0f;
    a[c] += g;
    q[c] += g * (xv - mv[c]);
  }
  std::vector<float> k1(C), k2(C), k3(C);
  for (int64_t c = 0; c < C; ++c) {
    const double is = invstd[c];
    db[c] = static_cast<float>(a[c]);
    dw[c] = static_cast<float>(q[c] * is);                 // Σ g·x̂
    // dx = w·is·(g − Σg/R − x̂·Σg x̂/R) = k1·g − k2 − k3·(x − mean)
    k1[c] = static_cast<float>(w[c] * is);
    k2[c] = static_cast<float>(w[c] * is * a[c] / R);
    k3[c] = static_cast<float>(w[c] * is * is * is * q[c] / R);
  }
  const std::vector<float> k1t = tile(k1, C, P), k2t = tile(k2, C, P), k3t = tile(k3, C, P);
  const float* k1p = k1t.data();
  const float* k2p = k2t.data();
  const float* k3p = k3t.data();
  at::parallel_for(0, np, CHUNK_PERIODS, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const T* xp = x + p * P;
      const T* gp = dy + p * P;
      T* dp = dx + p * P;
#pragma omp simd
      for (int64_t i = 0; i < P; ++i) {
        const float xv = IO<T>::ld(xp, i);
        float g = IO<T>::ld(gp, i);
        if (relu) g = (xv * sc[i] + sh[i]) > 0.0f ? g : 0.0f;
        IO<T>::st(dp, i, k1p[i] * g - k2p[i] - k3p[i] * (xv - mp[i]));
      }
    }
  });
  for (int64_t i = np * P; i < total; ++i) {
    const int64_t c = i % C;
    const float xv = IO<T>::ld(x, i);
    float g = IO<T>::ld(dy, i);
    if (relu) g = (xv * scv[c] + shv[c]) > 0.0f ? g : 0.0f;
    IO<T>::st(dx, i, k1[c] * g - k2[c] - k3[c] * (xv - mv[c]));
  }
}

template <typename T>
void bn_apply(const T* x, T* y, int64_t R, int64_t C, const std::vector<float>& scv,
              const std::vector<float>& shv, bool relu) {
  if (relu) bn_apply_t<T, true>(x, y, R, C, scv, shv);
  else bn_apply_t<T, false>(x, y, R, C, scv, shv);
}

template <typename T>
void bn_bwd(const T* x, const T* dy, T* dx, int64_t R, int64_t C, const float* mean,
            const float* invstd, const float* w, const float* b, bool relu, float* dw, float* db) {
  if (relu) bn_bwd_t<T, true>(x, dy, dx, R, C, mean, invstd, w, b, dw, db);
  else bn_bwd_t<T, false>(x, dy, dx, R, C, mean, invstd, w, b, dw, db);
}

void check_bn(const at::Tensor& x) {
  TORCH_CHECK(x.dim() == 2 && x.is_contiguous() && x.device().is_cpu(),
              "bn: x must be a contiguous (R, C) CPU tensor");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kBFloat16,
              "bn: x must be fp32 or bf16");
}

}  // namespace

// Returns (y, mean, invstd, var_unbiased); mean/invstd/var fp32 (C,).
std::vector<at::Tensor> bn_train_fwd(at::Tensor x, at::Tensor w, at::Tensor b, double eps,
                                     bool relu) {
  check_bn(x);
  const int64_t R = x.size(0), C = x.size(1);
  TORCH_CHECK(R >= 1, "bn: need at least one row");
  at::Tensor wf = w.to(at::kFloat).contiguous(), bf = b.to(at::kFloat).contiguous();
  std::vector<double> sum(C), sq(C);
  if (x.scalar_type() == at::kFloat)
    bn_stats<float>(x.data_ptr<float>(), R, C, sum.data(), sq.data());
  else
    bn_stats<uint16_t>(reinterpret_cast<const uint16_t*>(x.data_ptr<at::BFloat16>()), R, C,
                       sum.data(), sq.data());
  auto fopt = x.options().dtype(at::kFloat);
  at::Tensor mean = at::empty({C}, fopt), invstd = at::empty({C}, fopt), varu = at::empty({C}, fopt);
  std::vector<float> sc(C), sh(C);
  const float* pw = wf.data_ptr<float>();
  const float* pb = bf.data_ptr<float>();
  for (int64_t c = 0; c < C; ++c) {
    const double m = sum[c] / R;
    double v = sq[c] / R - m * m;
    v = v > 0.0 ? v : 0.0;
    const double is = 1.0 / std::sqrt(v + eps);
    mean.data_ptr<float>()[c] = static_cast<float>(m);
    invstd.data_ptr<float>()[c] = static_cast<float>(is);
    varu.data_ptr<float>()[c] = static_cast<float>(R > 1 ? v * R / (R - 1) : v);
    sc[c] = static_cast<float>(is * pw[c]);
    sh[c] = static_cast<float>(pb[c] - m * is * pw[c]);
  }
  at::Tensor y = at::empty_like(x);
  if (x.scalar_type() == at::kFloat)
    bn_apply<float>(x.data_ptr<float>(), y.data_ptr<float>(), R, C, sc, sh, relu);
  else
    bn_apply<uint16_t>(reinterpret_cast<const uint16_t*>(x.data_ptr<at::BFloat16>()),
                       reinterpret_cast<uint16_t*>(y.data_ptr<at::BFloat16>()), R, C, sc, sh,
                       relu);
  return {y, mean, invstd, varu};
}

// Returns (dx, dw, db).
std::vector<at::Tensor> bn_train_bwd(at::Tensor dy, at::Tensor x, at::Tensor mean,
                                     at::Tensor invstd, at::Tensor w, at::Tensor b, bool relu) {
  check_bn(x);
  dy = dy.to(x.scalar_type()).contiguous();
  const int64_t R = x.size(0), C = x.size(1);
  at::Tensor wf = w.to(at::kFloat).contiguous(), bf = b.to(at::kFloat).contiguous();
  at::Tensor mf = mean.to(at::kFloat).contiguous(), isf = invstd.to(at::kFloat).contiguous();
  at::Tensor dx = at::empty_like(x);
  at::Tensor dw = at::empty({C}, x.options().dtype(at::kFloat));
  at::Tensor db = at::empty({C}, x.options().dtype(at::kFloat));
  if (x.scalar_type() == at::kFloat)
    bn_bwd<float>(x.data_ptr<float>(), dy.data_ptr<float>(), dx.data_ptr<float>(), R, C,
                  mf.data_ptr<float>(), isf.data_ptr<float>(), wf.data_ptr<float>(),
                  bf.data_ptr<float>(), relu, dw.data_ptr<float>(), db.data_ptr<float>());
  else
    bn_bwd<uint16_t>(reinterpret_cast<const uint16_t*>(x.data_ptr<at::BFloat16>()),
                     reinterpret_cast<const uint16_t*>(dy.data_ptr<at::BFloat16>()),
                     reinterpret_cast<uint16_t*>(dx.data_ptr<at::BFloat16>()), R, C,
                     mf.data_ptr<float>(), isf.data_ptr<float>(), wf.data_ptr<float>(),
                     bf.data_ptr<float>(), relu, dw.data_ptr<float>(), db.data_ptr<float>());
  return {dx, dw.to(w.scalar_type()), db.to(b.scalar_type())};
}
