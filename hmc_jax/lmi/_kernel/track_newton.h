// The tracking step's Newton iterations (hmc_jax/lmi/_jax_track.py, `_iterate`, then
// the certificate of `step`) for eight instances at once: every scalar of the
// reference is a vector of eight doubles, one per instance ("SIMD over instances"),
// so that the small blocks (11, 5, 4, 4, 4, 1 for the paper's channel) cost no
// vector lanes (docs/engine.md, "The CPU kernel").
//
// The arithmetic is the pure-JAX reference's, operation for operation: the same HKM
// equations, the same right-looking Cholesky with its pivot-replacement rule, the same
// refined Schur solve, the same bisection of pivot tests for the step lengths; only
// the summation order of reductions differs, so the two agree to rounding
// (tests/test_track_kernel.py). A basis matrix F_ij that is zero on a block in all
// eight instances is skipped, and L⁻¹F_ij is formed from its nonzero entries only.
//
// Layout per instance (row-major; every k×k block flattened, the blocks of all LMI
// groups concatenated, T = Σ k²): F0 (T), the basis as its values at the structural
// nonzeros (nnz; their (j, t) positions are attributes, the same for every instance),
// v (N), S (T), Z (T), flags as int32.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <utility>
#include <vector>

namespace hmc_track {

#ifndef HMC_KERNEL_LANES
#error "HMC_KERNEL_LANES (doubles per vector) is set by the build (hmc_jax.lmi._kernel)"
#endif
constexpr int kLanes = HMC_KERNEL_LANES;
typedef double V __attribute__((vector_size(8 * kLanes)));
typedef int64_t VM __attribute__((vector_size(8 * kLanes)));  // lane mask: 0 or −1

// HMC_KERNEL_PROFILE (a build for `perf`, not the cache's): the large functions kept
// out of line so that a profile names them; otherwise inlined as usual.
#ifdef HMC_KERNEL_PROFILE
#define HMC_FN inline __attribute__((noinline))
#else
#define HMC_FN inline
#endif

constexpr int kMaxK = 16;  // largest LMI block
constexpr int kMaxN = 32;  // longest decision vector

inline V splat(double x) { return V{} + x; }
inline bool any(VM m) {  // branch-free reductions (vectorised)
  int64_t r = 0;
  for (int u = 0; u < kLanes; ++u) r |= m[u];
  return r != 0;
}
inline bool all(VM m) {
  int64_t r = -1;
  for (int u = 0; u < kLanes; ++u) r &= m[u];
  return r != 0;
}
inline VM isnan_(V x) { return x != x; }
inline V select(VM m, V a, V b) { return m ? a : b; }
// NaN-propagating min / max, as jnp.minimum / jnp.maximum
inline V nmin(V a, V b) {
  return select(isnan_(a) | isnan_(b), splat(NAN), select(a < b, a, b));
}
inline V nmax(V a, V b) {
  return select(isnan_(a) | isnan_(b), splat(NAN), select(a > b, a, b));
}
inline V vsqrt(V x) {
  V r;
  for (int u = 0; u < kLanes; ++u) r[u] = std::sqrt(x[u]);
  return r;
}
inline V vabs(V x) { return select(x < 0.0, -x, x); }
inline VM finite(V x) { return (x == x) & (vabs(x) <= splat(1.79769313486231570e308)); }

// Right-looking Cholesky F = L Lᵀ as _jax_linalg._cholesky_unrolled: a pivot that is
// not > 0 is divided by sqrt(1) (L stays finite); ok = every L_jj > 0. Only the lower
// triangle of the trailing matrix is updated and read.
HMC_FN VM cholesky(const V* F, V* L, int k) {
  V A[kMaxK * kMaxK];
  std::memcpy(A, F, sizeof(V) * k * k);
  VM ok = VM{} - 1;
  for (int j = 0; j < k; ++j) {
    const V piv = A[j * k + j];
    // the reference divides by the root (a reciprocal would round differently)
    const V den = vsqrt(select(piv > 0.0, piv, splat(1.0)));
    for (int i = 0; i < j; ++i) L[i * k + j] = splat(0.0);
    for (int i = j; i < k; ++i) L[i * k + j] = A[i * k + j] / den;
    ok &= (L[j * k + j] > 0.0);
    for (int i = j + 1; i < k; ++i) {
      const V ci = L[i * k + j];
      for (int l = j + 1; l <= i; ++l) A[i * k + l] -= ci * L[l * k + j];
    }
  }
  return ok;
}

// L⁻¹ of lower-triangular L by forward substitution, row by row (_tril_inverse_unrolled).
HMC_FN void tril_inverse(const V* L, V* X, int k) {
  for (int i = 0; i < k; ++i) {
    V r[kMaxK];
    for (int c = 0; c < k; ++c) r[c] = splat(c == i ? 1.0 : 0.0);
    for (int l = 0; l < i; ++l) {
      const V Lil = L[i * k + l];
      for (int c = 0; c <= l; ++c) r[c] -= Lil * X[l * k + c];
    }
    const V d = L[i * k + i];
    for (int c = 0; c < k; ++c) X[i * k + c] = r[c] / d;
  }
}

// Lanes where every pivot of symmetric F is > 0 (_is_pd_unrolled: no square roots).
HMC_FN VM is_pd(const V* F, int k) {
  V A[kMaxK * kMaxK];
  std::memcpy(A, F, sizeof(V) * k * k);
  VM ok = VM{} - 1;
  for (int j = 0; j < k; ++j) {
    const V piv = A[j * k + j];
    ok &= (piv > 0.0);
    if (!any(ok)) return ok;
    const V p = select(piv > 0.0, piv, splat(1.0));
    for (int i = j + 1; i < k; ++i) {
      const V f = A[i * k + j] / p;
      for (int l = j + 1; l <= i; ++l) A[i * k + l] -= f * A[l * k + j];
    }
  }
  return ok;
}

// C = A B (k×k).
HMC_FN void matmul(const V* A, const V* B, V* C, int k) {
  for (int i = 0; i < k; ++i) {
    V row[kMaxK];
    for (int c = 0; c < k; ++c) row[c] = splat(0.0);
    for (int l = 0; l < k; ++l) {
      const V a = A[i * k + l];
      for (int c = 0; c < k; ++c) row[c] += a * B[l * k + c];
    }
    std::memcpy(C + i * k, row, sizeof(V) * k);
  }
}

// C = A B (k×k) for lower-triangular A: the dense product without its terms 0 · B
// (bit for bit the same for finite B, as in `schur`).
HMC_FN void matmul_lower(const V* A, const V* B, V* C, int k) {
  for (int i = 0; i < k; ++i) {
    V row[kMaxK];
    for (int c = 0; c < k; ++c) row[c] = splat(0.0);
    for (int l = 0; l <= i; ++l) {
      const V a = A[i * k + l];
      for (int c = 0; c < k; ++c) row[c] += a * B[l * k + c];
    }
    std::memcpy(C + i * k, row, sizeof(V) * k);
  }
}

// C = Aᵀ A for lower-triangular A (S⁻¹ = L⁻ᵀ L⁻¹).
HMC_FN void gram_lower(const V* A, V* C, int k) {
  for (int i = 0; i < k; ++i)
    for (int c = i; c < k; ++c) {
      V s = splat(0.0);
      for (int l = c; l < k; ++l) s += A[l * k + i] * A[l * k + c];
      C[i * k + c] = s;
      C[c * k + i] = s;
    }
}

inline void symmetrise(V* X, int k) {
  for (int i = 0; i < k; ++i)
    for (int j = i + 1; j < k; ++j) {
      const V s = (X[i * k + j] + X[j * k + i]) / 2.0;
      X[i * k + j] = s;
      X[j * k + i] = s;
    }
}

struct Layout {
  std::vector<int> k, off;  // per block: size, offset in T
  int T = 0, N = 0, nu = 0;
};

struct Settings {
  int count, a_index, bisect;
  double gap_target, step_frac, margin;
};

// The step length of _jax_ipm._max_step, per lane: min(1, frac·α*), α* the largest
// α ≤ 1/frac (bisected in log scale from the Frobenius bound) with X + αΔX ≻ 0 on
// every block. D: work space (T).
HMC_FN V max_step(const Layout& lay, const V* Li, const V* dX, double frac, int bisect,
                  V* D) {
  V nrm2 = splat(0.0);
  for (size_t b = 0; b < lay.k.size(); ++b) {
    const int k = lay.k[b], o = lay.off[b];
    V tmp[kMaxK * kMaxK];
    matmul_lower(Li + o, dX + o, tmp, k);  // L⁻¹ ΔX
    for (int i = 0; i < k; ++i)      // (L⁻¹ ΔX) L⁻ᵀ
      for (int j = 0; j < k; ++j) {
        V s = splat(0.0);
        for (int l = 0; l <= j; ++l) s += tmp[i * k + l] * Li[o + j * k + l];
        D[o + i * k + j] = s;
      }
    symmetrise(D + o, k);
    for (int x = 0; x < k * k; ++x) nrm2 += D[o + x] * D[o + x];
  }
  const V nrm = vsqrt(nrm2);
  const V hi0 = splat(1.0 / frac);
  V hi = hi0;
  V lo = nmin(0.999 / nmax(nrm, splat(1e-300)), hi);
  auto feasible = [&](V alpha) {
    VM ok = VM{} - 1;
    for (size_t b = 0; b < lay.k.size() && any(ok); ++b) {
      const int k = lay.k[b], o = lay.off[b];
      V A[kMaxK * kMaxK];
      for (int i = 0; i < k; ++i)
        for (int j = 0; j < k; ++j)
          A[i * k + j] = (i == j ? splat(1.0) : splat(0.0)) + alpha * D[o + i * k + j];
      ok &= is_pd(A, k);
    }
    return ok;
  };
  const VM ok_hi = feasible(hi);
  if (!all(ok_hi)) {
    for (int i = 0; i < bisect; ++i) {
      const V mid = vsqrt(lo * hi);
      const VM f = feasible(mid);
      lo = select(~ok_hi & f, mid, lo);
      hi = select(~ok_hi & ~f, mid, hi);
    }
  }
  return nmin(splat(1.0), frac * select(ok_hi, hi0, lo));
}

// A nonzero of the basis: F_j's entry (r, c) of block b (offset t in T), nonzero for
// some data; its value per lane is Work::fz[e].
struct Entry {
  int j, b, r, c, t;
};

// Work arrays of one group of lanes.
struct Work {
  std::vector<V> F, Rp, LS, LiS, Sinv, LZ, LiZ, U, W, dS, dZ, D, tmp, tmp2, fz, Dm, SD;
  std::vector<Entry> nz;   // the basis' nonzeros, by block then j (Pattern::nz)
  std::vector<char> zero;  // (N × blocks): F_j structurally zero on block b
  // (N × blocks): the columns c of U_j = L⁻¹F_j that can be nonzero on block b, in
  // increasing order, each with its first row that can be (U_j[a, c] ≠ 0 only for
  // a ≥ r0): `schur` skips the structural zeros of U_j (issue 31's profile: the dense
  // U_j Z products were a third of a solve)
  std::vector<std::vector<std::pair<int, int>>> cols;
  // the pattern is the call's: copied in once per range of instances, not per lane group
  Work(const Layout& lay, const std::vector<Entry>& entries, const std::vector<char>& zeros)
      : F(lay.T), Rp(lay.T), LS(lay.T), LiS(lay.T), Sinv(lay.T), LZ(lay.T), LiZ(lay.T),
        U(lay.N * kMaxK * kMaxK), W(lay.N * kMaxK * kMaxK), dS(lay.T), dZ(lay.T), D(lay.T),
        tmp(lay.T), tmp2(lay.T), fz(entries.size()), Dm(lay.T), SD(lay.T), nz(entries),
        zero(zeros), cols(zeros.size()) {
    const int nb = static_cast<int>(lay.k.size());
    for (const Entry& q : entries) {
      auto& cj = cols[q.j * nb + q.b];
      auto it = std::find_if(cj.begin(), cj.end(), [&](const auto& p) { return p.first >= q.c; });
      if (it != cj.end() && it->first == q.c) it->second = std::min(it->second, q.r);
      else cj.insert(it, {q.c, q.r});
    }
  }
};

// The basis given as its structural nonzeros: per entry e its j and flat position t
// (static, the same for every instance) and, per instance, the values Fz (nnz). The
// entries are ordered by (block, j) once here; per lane group only the values move.
struct Pattern {
  std::vector<Entry> nz;    // by block, then j, then position
  std::vector<int> source;  // entry → index into the instance's values
  std::vector<char> zero;   // (N × blocks)
};

inline Pattern make_pattern(const Layout& lay, const int64_t* js, const int64_t* ts,
                            int64_t nnz) {
  const int nb = static_cast<int>(lay.k.size());
  std::vector<int> where(lay.T);
  for (int b = 0; b < nb; ++b)
    for (int x = 0; x < lay.k[b] * lay.k[b]; ++x) where[lay.off[b] + x] = b;
  std::vector<Entry> tmp;
  for (int64_t e = 0; e < nnz; ++e) {
    const int t = static_cast<int>(ts[e]), b = where[t], k = lay.k[b], rc = t - lay.off[b];
    tmp.push_back({static_cast<int>(js[e]), b, rc / k, rc % k, t});
  }
  std::vector<int> idx(tmp.size());
  for (size_t e = 0; e < idx.size(); ++e) idx[e] = static_cast<int>(e);
  std::stable_sort(idx.begin(), idx.end(), [&](int a, int c) {
    return tmp[a].b != tmp[c].b ? tmp[a].b < tmp[c].b : tmp[a].j < tmp[c].j;
  });
  Pattern p;
  p.zero.assign(lay.N * nb, 1);
  for (int e : idx) {
    p.nz.push_back(tmp[e]);
    p.source.push_back(e);
    p.zero[tmp[e].j * nb + tmp[e].b] = 0;
  }
  return p;
}

// The values of instances lo..lo+7 (the last repeated past hi) in the pattern's order.
inline void gather_values(const Pattern& p, const double* vals, int64_t nnz, int64_t lo,
                          int64_t hi, Work& w) {
  const double* src[kLanes];
  for (int u = 0; u < kLanes; ++u) src[u] = vals + std::min(lo + u, hi - 1) * nnz;
  for (size_t e = 0; e < p.nz.size(); ++e) {
    V x;
    for (int u = 0; u < kLanes; ++u) x[u] = src[u][p.source[e]];
    w.fz[e] = x;
  }
}

// F0 + Σ_j v_j F_j on every block.
HMC_FN void evaluate(const Layout& lay, const V* F0, const Work& w, const V* v, V* F) {
  std::memcpy(F, F0, sizeof(V) * lay.T);
  for (size_t e = 0; e < w.nz.size(); ++e) F[w.nz[e].t] += v[w.nz[e].j] * w.fz[e];
}

// ∑ over blocks of tr(X Y) = Σ X[k,l] Y[l,k] (_jax_ipm._tr).
HMC_FN V trace_prod(const Layout& lay, const V* X, const V* Y) {
  V g = splat(0.0);
  for (size_t b = 0; b < lay.k.size(); ++b) {
    const int k = lay.k[b], o = lay.off[b];
    for (int i = 0; i < k; ++i)
      for (int j = 0; j < k; ++j) g += X[o + i * k + j] * Y[o + j * k + i];
  }
  return g;
}

// 𝒜*(X)_j = Σ_b Σ_kl F_j[k,l] X[k,l] over the basis' nonzeros (_jax_ipm._adj).
HMC_FN void adjoint(const Layout& lay, const Work& w, const V* X, V* out) {
  for (int j = 0; j < lay.N; ++j) out[j] = splat(0.0);
  for (size_t q = 0; q < w.nz.size(); ++q) out[w.nz[q].j] += w.fz[q] * X[w.nz[q].t];
}

// out = 𝒜(Δv) + R (_jax_ipm._lin plus a residual).
HMC_FN void lin_plus(const Layout& lay, const Work& w, const V* dv, const V* R, V* out) {
  std::memcpy(out, R, sizeof(V) * lay.T);
  for (size_t q = 0; q < w.nz.size(); ++q) out[w.nz[q].t] += dv[w.nz[q].j] * w.fz[q];
}

// Per block: Cholesky factors and inverses of S (and S⁻¹ = L⁻ᵀL⁻¹) and of Z, into w.
// Returns whether S factored; *okZ whether Z did.
HMC_FN VM factors(const Layout& lay, const V* S, const V* Z, Work& w, VM* okZ) {
  VM okS = VM{} - 1, oz = VM{} - 1;
  for (size_t b = 0; b < lay.k.size(); ++b) {
    const int k = lay.k[b], o = lay.off[b];
    okS &= cholesky(S + o, w.LS.data() + o, k);
    tril_inverse(w.LS.data() + o, w.LiS.data() + o, k);
    gram_lower(w.LiS.data() + o, w.Sinv.data() + o, k);
    oz &= cholesky(Z + o, w.LZ.data() + o, k);
    tril_inverse(w.LZ.data() + o, w.LiZ.data() + o, k);
  }
  *okZ = oz;
  return okS;
}

// The factored Schur complement (_jax_ipm._chol_solver) and its refined solve.
struct Schur {
  int N;
  V M[kMaxN * kMaxN], d[kMaxN], LiM[kMaxN * kMaxN];

  void solve0(const V* r, V* x) const {
    V dr[kMaxN], y[kMaxN];
    for (int i = 0; i < N; ++i) dr[i] = d[i] * r[i];
    for (int i = 0; i < N; ++i) {
      V s = splat(0.0);
      for (int l = 0; l <= i; ++l) s += LiM[i * N + l] * dr[l];
      y[i] = s;
    }
    for (int i = 0; i < N; ++i) {
      V s = splat(0.0);
      for (int l = i; l < N; ++l) s += LiM[l * N + i] * y[l];
      x[i] = d[i] * s;
    }
  }
  // x = M⁻¹ rhs with two steps of iterative refinement against M itself
  void solve(const V* rhs, V* x) const {
    V res[kMaxN], corr[kMaxN];
    solve0(rhs, x);
    for (int it = 0; it < 2; ++it) {
      for (int j = 0; j < N; ++j) {
        V s = splat(0.0);
        for (int l = 0; l < N; ++l) s += M[j * N + l] * x[l];
        res[j] = rhs[j] - s;
      }
      solve0(res, corr);
      for (int j = 0; j < N; ++j) x[j] += corr[j];
    }
  }
};

// M_jl = Σ_b ⟨L⁻¹F_j, L⁻¹F_l Z⟩ (_jax_ipm._schur; L⁻¹ of S from `factors`), upper
// triangle mirrored (the reference symmetrises the full product: equal to rounding),
// factored with diagonal scaling and a ridge where a pivot fails. Returns okM.
HMC_FN VM schur(const Layout& lay, const V* Z, Work& w, Schur& sc) {
  const int N = lay.N, nb = static_cast<int>(lay.k.size());
  sc.N = N;
  V* M = sc.M;
  for (int x = 0; x < N * N; ++x) M[x] = splat(0.0);
  size_t e = 0;
  for (int b = 0; b < nb; ++b) {
    const int k = lay.k[b], o = lay.off[b], kk = k * k;
    const V* Li = w.LiS.data() + o;
    for (int j = 0; j < N; ++j)
      if (!w.zero[j * nb + b])
        for (int x = 0; x < kk; ++x) w.U[j * kk + x] = splat(0.0);
    for (; e < w.nz.size() && w.nz[e].b == b; ++e) {  // U_j = L⁻¹ F_j (L⁻¹ lower)
      const Entry& q = w.nz[e];
      V* Uj = w.U.data() + q.j * kk;
      const V f = w.fz[e];
      for (int a = q.r; a < k; ++a) Uj[a * k + q.c] += Li[a * k + q.r] * f;
    }
    // W_j = U_j Z and ⟨U_j, W_l⟩ over the entries of U_j that can be nonzero only, in
    // the dense loops' order: a skipped term is a structural 0 · (finite), and adding
    // ±0 to a sum that starts at +0 never changes it, so the result is the dense
    // loops' bit for bit (tests/test_lmi_kernel.py compares with the JAX step)
    for (int j = 0; j < N; ++j) {
      if (w.zero[j * nb + b]) continue;
      const auto& cj = w.cols[j * nb + b];
      const V* Uj = w.U.data() + j * kk;
      V* Wj = w.W.data() + j * kk;
      for (int i = 0; i < k; ++i) {
        V row[kMaxK];
        for (int c = 0; c < k; ++c) row[c] = splat(0.0);
        for (const auto& [l, r0] : cj) {
          if (r0 > i) continue;
          const V a = Uj[i * k + l];
          for (int c = 0; c < k; ++c) row[c] += a * Z[o + l * k + c];
        }
        std::memcpy(Wj + i * k, row, sizeof(V) * k);
      }
    }
    for (int j = 0; j < N; ++j) {
      if (w.zero[j * nb + b]) continue;
      const auto& cj = w.cols[j * nb + b];
      const V* Uj = w.U.data() + j * kk;
      for (int l = j; l < N; ++l) {
        if (w.zero[l * nb + b]) continue;
        const V* Wl = w.W.data() + l * kk;
        V s = splat(0.0);
        for (int i = 0; i < k; ++i)
          for (const auto& [c, r0] : cj)
            if (r0 <= i) s += Uj[i * k + c] * Wl[i * k + c];
        M[j * N + l] += s;
      }
    }
  }
  for (int j = 0; j < N; ++j)
    for (int l = j + 1; l < N; ++l) M[l * N + j] = M[j * N + l];
  V Ms[kMaxN * kMaxN], LM[kMaxN * kMaxN];
  for (int j = 0; j < N; ++j) sc.d[j] = 1.0 / vsqrt(nmax(M[j * N + j], splat(1e-300)));
  for (int j = 0; j < N; ++j)
    for (int l = 0; l < N; ++l) Ms[j * N + l] = M[j * N + l] * sc.d[j] * sc.d[l];
  VM okM = cholesky(Ms, LM, N);
  if (!all(okM)) {  // near convergence a pivot can round to ≤ 0: Ms + ridge·I there
    V L2[kMaxN * kMaxN];
    for (int j = 0; j < N; ++j) Ms[j * N + j] += 1e-12;
    const VM ok2 = cholesky(Ms, L2, N);
    for (int x = 0; x < N * N; ++x) LM[x] = select(okM, LM[x], L2[x]);
    okM |= ok2;
  }
  tril_inverse(LM, sc.LiM, N);
  return okM;
}

// Per block out = P X Q (k×k products through w.tmp).
HMC_FN void sandwich(const Layout& lay, const V* P, const V* X, const V* Q, V* out, Work& w) {
  for (size_t b = 0; b < lay.k.size(); ++b) {
    const int k = lay.k[b], o = lay.off[b];
    matmul(P + o, X + o, w.tmp.data() + o, k);
    matmul(w.tmp.data() + o, Q + o, out + o, k);
  }
}

// One HKM Newton step towards S Z = μ_t I (_jax_track._newton). Returns the healthy lanes.
HMC_FN VM newton(const Layout& lay, const Settings& cfg, const V* F0, V* v, V* S, V* Z,
                 V* steps, Work& w) {
  const int N = lay.N, T = lay.T, nb = static_cast<int>(lay.k.size());
  evaluate(lay, F0, w, v, w.F.data());
  for (int t = 0; t < T; ++t) w.Rp[t] = w.F[t] - S[t];  // R_p = F(v) − S
  VM okZ;
  const VM okS = factors(lay, S, Z, w, &okZ);
  Schur sc;
  const VM okM = schur(lay, Z, w, sc);
  // right-hand side μ_t 𝒜*(S⁻¹) − c − 𝒜*(S⁻¹ R_p Z), as one adjoint of μ_t S⁻¹ − S⁻¹R_pZ
  const V mu_t = cfg.gap_target * vabs(v[cfg.a_index]) / static_cast<double>(lay.nu);
  sandwich(lay, w.Sinv.data(), w.Rp.data(), Z, w.tmp2.data(), w);
  for (int t = 0; t < T; ++t) w.tmp2[t] = mu_t * w.Sinv[t] - w.tmp2[t];
  V rhs[kMaxN], dv[kMaxN];
  adjoint(lay, w, w.tmp2.data(), rhs);
  rhs[cfg.a_index] -= 1.0;
  sc.solve(rhs, dv);
  // ΔS = 𝒜(Δv) + R_p, ΔZ = sym(μ_t S⁻¹ − Z − S⁻¹ ΔS Z)
  lin_plus(lay, w, dv, w.Rp.data(), w.dS.data());
  sandwich(lay, w.Sinv.data(), w.dS.data(), Z, w.tmp2.data(), w);
  for (int t = 0; t < T; ++t) w.dZ[t] = mu_t * w.Sinv[t] - Z[t] - w.tmp2[t];
  for (int b = 0; b < nb; ++b) symmetrise(w.dZ.data() + lay.off[b], lay.k[b]);
  V ap = max_step(lay, w.LiS.data(), w.dS.data(), cfg.step_frac, cfg.bisect, w.D.data());
  V ad = max_step(lay, w.LiZ.data(), w.dZ.data(), cfg.step_frac, cfg.bisect, w.D.data());
  VM fin = finite(ap) & finite(ad);
  for (int j = 0; j < N; ++j) fin &= finite(dv[j]);
  const VM healthy = okS & okZ & okM & fin;
  ap = select(healthy, ap, splat(0.0));
  ad = select(healthy, ad, splat(0.0));
  for (int j = 0; j < N; ++j) v[j] += ap * dv[j];
  for (int t = 0; t < T; ++t) S[t] += ap * w.dS[t];
  for (int t = 0; t < T; ++t) Z[t] += ad * w.dZ[t];
  for (int b = 0; b < nb; ++b) symmetrise(Z + lay.off[b], lay.k[b]);
  steps[0] = ap;
  steps[1] = ad;
  return healthy;
}

// ---------------------------------------------------------------- interior-point solve

struct IPMSettings {
  int max_iter, budget, a_index, bisect, bisect_pred;
  double gap_tol, feas_tol, dual_tol, inf_tol, step_frac, warm_gap;
};

// The state of _jax_ipm.IPMState for eight lanes.
struct IPMLanes {
  std::vector<V> v, S, Z, snap_v, snap_Z;
  VM done, converged, infeasible, warm, snap_ok, it;
  V info[3];
  IPMLanes(const Layout& lay)
      : v(lay.N), S(lay.T), Z(lay.T), snap_v(lay.N), snap_Z(lay.T) {}
};

constexpr double kCentreFactor = 10.0;  // _jax_ipm.CENTRE_FACTOR

// One predictor-corrector iteration (_jax_ipm.step) on every lane; `f0` = ‖F₀‖_F.
HMC_FN void ipm_step(const Layout& lay, const IPMSettings& cfg, const V* F0, V f0,
                     IPMLanes& st, Work& w) {
  const int N = lay.N, T = lay.T, nb = static_cast<int>(lay.k.size());
  const double nu = static_cast<double>(lay.nu);
  // residuals at the state (_jax_ipm.residuals)
  evaluate(lay, F0, w, st.v.data(), w.F.data());
  for (int t = 0; t < T; ++t) w.Rp[t] = w.F[t] - st.S[t];
  V adjZ[kMaxN], rp2 = splat(0.0), rd2 = splat(0.0), ca2 = splat(0.0), dual = splat(0.0);
  adjoint(lay, w, st.Z.data(), adjZ);
  for (int jj = 0; jj < N; ++jj) {
    const V rd = (jj == cfg.a_index ? splat(1.0) : splat(0.0)) - adjZ[jj];
    rd2 += rd * rd;
    const V crd = (jj == cfg.a_index ? splat(1.0) : splat(0.0)) - rd;  // c − R_d
    ca2 += crd * crd;
  }
  for (int t = 0; t < T; ++t) {
    rp2 += w.Rp[t] * w.Rp[t];
    dual += F0[t] * st.Z[t];
  }
  dual = -dual;
  const V gap = trace_prod(lay, st.S.data(), st.Z.data());
  const V rel_p = vsqrt(rp2) / (1.0 + f0);
  const V rel_d = vsqrt(rd2) / 2.0;
  const V rel_gap = gap / nmax(vabs(st.v[cfg.a_index]), splat(1e-12));
  const V mu = gap / nu;
  const VM converged = (rel_p <= cfg.feas_tol) & (rel_d <= cfg.dual_tol) & (rel_gap <= cfg.gap_tol);
  const VM farkas = (rel_p > cfg.feas_tol) & (dual > 0.0) & (vsqrt(ca2) <= cfg.inf_tol * dual);
  const VM take_snap = ~st.snap_ok & (rel_p <= cfg.feas_tol) & (rel_gap <= cfg.warm_gap) &
                       (~st.warm | (st.it >= 1));
  VM okZ;
  const VM okS = factors(lay, st.S.data(), st.Z.data(), w, &okZ);  // okZ unused, as there
  Schur sc;
  const VM okM = schur(lay, st.Z.data(), w, sc);
  // base = −c − 𝒜*(S⁻¹R_pZ), and 𝒜*(S⁻¹)
  V base[kMaxN], adjSinv[kMaxN];
  sandwich(lay, w.Sinv.data(), w.Rp.data(), st.Z.data(), w.tmp2.data(), w);
  adjoint(lay, w, w.tmp2.data(), base);
  for (int jj = 0; jj < N; ++jj) base[jj] = (jj == cfg.a_index ? splat(-1.0) : splat(0.0)) - base[jj];
  adjoint(lay, w, w.Sinv.data(), adjSinv);
  const VM centre = st.warm & (st.it == 0) & (rel_gap <= kCentreFactor * cfg.warm_gap);

  std::vector<V>& Dm = w.Dm;  // the corrector's second-order term ΔS_aff ΔZ_aff
  std::vector<V>& SD = w.SD;  // S⁻¹ D
  V dv[kMaxN], sigma_mu = splat(0.0), sigma = splat(0.0), ap, ad;
  for (int half = 0; half < 2; ++half) {
    // direction for the target σμ and D (zero in the predictor)
    V rhs[kMaxN], adjSD[kMaxN];
    if (half == 0) std::fill(SD.begin(), SD.end(), splat(0.0));
    else for (size_t b = 0; b < lay.k.size(); ++b)
      matmul(w.Sinv.data() + lay.off[b], Dm.data() + lay.off[b], SD.data() + lay.off[b], lay.k[b]);
    adjoint(lay, w, SD.data(), adjSD);
    for (int jj = 0; jj < N; ++jj) rhs[jj] = base[jj] + sigma_mu * adjSinv[jj] - adjSD[jj];
    sc.solve(rhs, dv);
    lin_plus(lay, w, dv, w.Rp.data(), w.dS.data());
    sandwich(lay, w.Sinv.data(), w.dS.data(), st.Z.data(), w.tmp2.data(), w);
    for (int t = 0; t < T; ++t)
      w.dZ[t] = sigma_mu * w.Sinv[t] - st.Z[t] - w.tmp2[t] - SD[t];
    for (int b = 0; b < nb; ++b) symmetrise(w.dZ.data() + lay.off[b], lay.k[b]);
    const int nbis = half == 0 ? cfg.bisect_pred : cfg.bisect;
    ap = max_step(lay, w.LiS.data(), w.dS.data(), cfg.step_frac, nbis, w.D.data());
    ad = max_step(lay, w.LiZ.data(), w.dZ.data(), cfg.step_frac, nbis, w.D.data());
    if (half == 0) {
      for (int t = 0; t < T; ++t) {
        w.tmp[t] = st.S[t] + ap * w.dS[t];
        w.tmp2[t] = st.Z[t] + ad * w.dZ[t];
      }
      const V mu_aff = trace_prod(lay, w.tmp.data(), w.tmp2.data()) / nu;
      V r = mu_aff / nmax(mu, splat(1e-300));
      V sig = r * r * r;
      sig = select(sig < 0.0, splat(0.0), select(sig > 1.0, splat(1.0), sig));  // clip
      sig = select(centre, splat(1.0), sig);
      sigma_mu = sig * mu;
      sigma = sig;
      for (size_t b = 0; b < lay.k.size(); ++b)
        matmul(w.dS.data() + lay.off[b], w.dZ.data() + lay.off[b], Dm.data() + lay.off[b], lay.k[b]);
    }
  }
  VM fin = finite(ap) & finite(ad);
  for (int jj = 0; jj < N; ++jj) fin &= finite(dv[jj]);
  const VM healthy = okS & okM & fin;
  const VM move = ~st.done & ~converged & ~farkas & healthy;
  ap = select(move, ap, splat(0.0));
  ad = select(move, ad, splat(0.0));
  for (int jj = 0; jj < N; ++jj) st.snap_v[jj] = select(take_snap, st.v[jj], st.snap_v[jj]);
  for (int t = 0; t < T; ++t) st.snap_Z[t] = select(take_snap, st.Z[t], st.snap_Z[t]);
  for (int jj = 0; jj < N; ++jj) st.v[jj] += ap * dv[jj];
  for (int t = 0; t < T; ++t) st.S[t] += ap * w.dS[t];
  for (int t = 0; t < T; ++t) st.Z[t] += ad * w.dZ[t];
  for (int b = 0; b < nb; ++b) symmetrise(st.Z.data() + lay.off[b], lay.k[b]);
  const VM was_done = st.done;
  st.done = st.done | converged | farkas | ~healthy;
  st.converged = st.converged | (~was_done & converged);
  st.infeasible = st.infeasible | (~was_done & farkas);
  st.it = st.it - move;  // move is 0 / −1
  st.info[0] = select(move, ap, st.info[0]);
  st.info[1] = select(move, ad, st.info[1]);
  st.info[2] = select(move, sigma, st.info[2]);
  st.snap_ok = st.snap_ok | take_snap;
}

// After the iterations, at the final point: whether F_i(v) + margin·I ≻ 0 on every
// block (Cholesky pivots: the certificate's decision), Σ tr(S Z), ‖F(v) − S‖²_F.
HMC_FN void check(const Layout& lay, const Settings& cfg, const V* F0, const V* v,
                  const V* S, const V* Z, VM* pivots, V* gap, V* rp2, Work& w) {
  evaluate(lay, F0, w, v, w.F.data());
  VM ok = VM{} - 1;
  V g = splat(0.0), r = splat(0.0);
  for (size_t b = 0; b < lay.k.size(); ++b) {
    const int k = lay.k[b], o = lay.off[b];
    V A[kMaxK * kMaxK];
    for (int i = 0; i < k; ++i)
      for (int j = 0; j < k; ++j)
        A[i * k + j] = w.F[o + i * k + j] + (i == j ? splat(cfg.margin) : splat(0.0));
    ok &= is_pd(A, k);
    for (int i = 0; i < k; ++i)
      for (int j = 0; j < k; ++j) g += S[o + i * k + j] * Z[o + j * k + i];
  }
  for (int t = 0; t < lay.T; ++t) {
    const V e = w.F[t] - S[t];
    r += e * e;
  }
  *pivots = ok;
  *gap = g;
  *rp2 = r;
}

// Transpose n consecutive values of each of the instances lo..lo+7 (the last one
// repeated past hi) into lane vectors, and back.
inline void gather(const double* in, int64_t lo, int64_t hi, int n, V* out) {
  const double* src[kLanes];
  for (int u = 0; u < kLanes; ++u) src[u] = in + std::min(lo + u, hi - 1) * static_cast<int64_t>(n);
  for (int t = 0; t < n; ++t) {
    V x;
    for (int u = 0; u < kLanes; ++u) x[u] = src[u][t];
    out[t] = x;
  }
}
inline void scatter(const V* in, int64_t lo, int64_t hi, int n, double* out) {
  for (int u = 0; u < kLanes && lo + u < hi; ++u) {
    double* dst = out + (lo + u) * static_cast<int64_t>(n);
    for (int t = 0; t < n; ++t) dst[t] = in[t][u];
  }
}

struct Outputs {
  double *v, *S, *Z, *steps, *gap, *rp2;
  int32_t *ok, *pivots;
};

// Instances [lo, hi): `count` Newton steps each, then the check at the final point.
inline void run_range(const Layout& lay, const Settings& cfg, int64_t lo, int64_t hi,
                      const double* F0, const Pattern& pat, const double* Fz, int64_t nnz,
                      const double* v_in, const double* S_in, const double* Z_in,
                      const int32_t* ok_in, const Outputs& out) {
  Work w(lay, pat.nz, pat.zero);
  const int N = lay.N, T = lay.T;
  std::vector<V> f0(T), v(N), S(T), Z(T);
  for (int64_t i0 = lo; i0 < hi; i0 += kLanes) {
    gather(F0, i0, hi, T, f0.data());
    gather_values(pat, Fz, nnz, i0, hi, w);
    gather(v_in, i0, hi, N, v.data());
    gather(S_in, i0, hi, T, S.data());
    gather(Z_in, i0, hi, T, Z.data());
    VM healthy;
    for (int u = 0; u < kLanes; ++u) healthy[u] = ok_in[std::min(i0 + u, hi - 1)] ? -1 : 0;
    V st[2] = {splat(0.0), splat(0.0)};
    for (int c = 0; c < cfg.count; ++c)
      healthy &= newton(lay, cfg, f0.data(), v.data(), S.data(), Z.data(), st, w);
    VM piv;
    V gap, rp2;
    check(lay, cfg, f0.data(), v.data(), S.data(), Z.data(), &piv, &gap, &rp2, w);
    scatter(v.data(), i0, hi, N, out.v);
    scatter(S.data(), i0, hi, T, out.S);
    scatter(Z.data(), i0, hi, T, out.Z);
    for (int u = 0; u < kLanes && i0 + u < hi; ++u) {
      const int64_t i = i0 + u;
      out.ok[i] = healthy[u] ? 1 : 0;
      out.pivots[i] = piv[u] ? 1 : 0;
      out.steps[2 * i] = st[0][u];
      out.steps[2 * i + 1] = st[1][u];
      out.gap[i] = gap[u];
      out.rp2[i] = rp2[u];
    }
  }
}

// The solve's iteration loop (_jax_ipm.run with loop = "while") on instances [lo, hi):
// each lane iterates while it is not done and below its budget (max_iter warm, budget
// cold), exactly as a vmapped lax.while_loop updates only the lanes whose condition holds.
struct IPMIO {  // per instance: doubles v (N), S, Z, snap_Z (T), info (3), snap_v (N);
  double *v, *S, *Z, *info, *snap_v, *snap_Z;  // int32 flags: done, converged,
  int32_t *done, *converged, *infeasible, *warm, *it, *snap_ok;  // infeasible, warm, it, snap_ok
};

inline void ipm_run_range(const Layout& lay, const IPMSettings& cfg, int64_t lo, int64_t hi,
                          const double* F0, const Pattern& pat, const double* Fz, int64_t nnz,
                          const IPMIO& in, const IPMIO& out) {
  Work w(lay, pat.nz, pat.zero);
  const int N = lay.N, T = lay.T;
  std::vector<V> f0(T);
  IPMLanes st(lay), nx(lay);
  auto flag = [&](const int32_t* p, int64_t i0) {
    VM m;
    for (int u = 0; u < kLanes; ++u) m[u] = p[std::min(i0 + u, hi - 1)] ? -1 : 0;
    return m;
  };
  for (int64_t i0 = lo; i0 < hi; i0 += kLanes) {
    gather(F0, i0, hi, T, f0.data());
    gather_values(pat, Fz, nnz, i0, hi, w);
    gather(in.v, i0, hi, N, st.v.data());
    gather(in.S, i0, hi, T, st.S.data());
    gather(in.Z, i0, hi, T, st.Z.data());
    gather(in.snap_v, i0, hi, N, st.snap_v.data());
    gather(in.snap_Z, i0, hi, T, st.snap_Z.data());
    V info[3];
    gather(in.info, i0, hi, 3, info);
    for (int q = 0; q < 3; ++q) st.info[q] = info[q];
    st.done = flag(in.done, i0);
    st.converged = flag(in.converged, i0);
    st.infeasible = flag(in.infeasible, i0);
    st.warm = flag(in.warm, i0);
    st.snap_ok = flag(in.snap_ok, i0);
    for (int u = 0; u < kLanes; ++u) st.it[u] = in.it[std::min(i0 + u, hi - 1)];
    V f2 = splat(0.0);
    for (int t = 0; t < T; ++t) f2 += f0[t] * f0[t];
    const V fn = vsqrt(f2);
    VM budget;
    for (int u = 0; u < kLanes; ++u) budget[u] = st.warm[u] ? cfg.max_iter : cfg.budget;
    for (int k = 0;; ++k) {
      const VM active = (VM{} + k < budget) & ~st.done;
      if (!any(active)) break;
      nx.v = st.v; nx.S = st.S; nx.Z = st.Z; nx.snap_v = st.snap_v; nx.snap_Z = st.snap_Z;
      nx.done = st.done; nx.converged = st.converged; nx.infeasible = st.infeasible;
      nx.warm = st.warm; nx.snap_ok = st.snap_ok; nx.it = st.it;
      for (int q = 0; q < 3; ++q) nx.info[q] = st.info[q];
      ipm_step(lay, cfg, f0.data(), fn, nx, w);
      for (int jj = 0; jj < N; ++jj) {
        st.v[jj] = select(active, nx.v[jj], st.v[jj]);
        st.snap_v[jj] = select(active, nx.snap_v[jj], st.snap_v[jj]);
      }
      for (int t = 0; t < T; ++t) {
        st.S[t] = select(active, nx.S[t], st.S[t]);
        st.Z[t] = select(active, nx.Z[t], st.Z[t]);
        st.snap_Z[t] = select(active, nx.snap_Z[t], st.snap_Z[t]);
      }
      st.done = active ? nx.done : st.done;
      st.converged = active ? nx.converged : st.converged;
      st.infeasible = active ? nx.infeasible : st.infeasible;
      st.snap_ok = active ? nx.snap_ok : st.snap_ok;
      st.it = active ? nx.it : st.it;
      for (int q = 0; q < 3; ++q) st.info[q] = select(active, nx.info[q], st.info[q]);
    }
    scatter(st.v.data(), i0, hi, N, out.v);
    scatter(st.S.data(), i0, hi, T, out.S);
    scatter(st.Z.data(), i0, hi, T, out.Z);
    scatter(st.snap_v.data(), i0, hi, N, out.snap_v);
    scatter(st.snap_Z.data(), i0, hi, T, out.snap_Z);
    for (int q = 0; q < 3; ++q) info[q] = st.info[q];
    scatter(info, i0, hi, 3, out.info);
    for (int u = 0; u < kLanes && i0 + u < hi; ++u) {
      const int64_t i = i0 + u;
      out.done[i] = st.done[u] ? 1 : 0;
      out.converged[i] = st.converged[u] ? 1 : 0;
      out.infeasible[i] = st.infeasible[u] ? 1 : 0;
      out.warm[i] = st.warm[u] ? 1 : 0;
      out.snap_ok[i] = st.snap_ok[u] ? 1 : 0;
      out.it[i] = static_cast<int32_t>(st.it[u]);
    }
  }
}

}  // namespace hmc_track
