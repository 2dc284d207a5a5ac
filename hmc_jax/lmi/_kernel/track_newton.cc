// XLA FFI bindings of the LMI kernels (track_newton.h): the tracking step's Newton
// iterations (HmcTrackNewton) and the solve's predictor-corrector loop (HmcIpmRun). The
// instances (every leading axis of the operands) are split over XLA's intra-op pool.
#include <condition_variable>
#include <initializer_list>
#include <mutex>
#include <string>
#include <utility>

#include "track_newton.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace hmc_track;

namespace {

// Split instances [0, batch) in chunks of whole lane groups over XLA's intra-op pool
// (threads ≤ 0: as many as the pool has), the last chunk on the calling thread.
template <typename F>
void parallel(ffi::ThreadPool& pool, int64_t batch, int64_t threads, const F& work) {
  const int64_t groups = (batch + kLanes - 1) / kLanes;
  int64_t nt = threads > 0 ? threads : pool.num_threads();
  nt = std::min<int64_t>(std::max<int64_t>(nt, 1), groups);
  if (nt <= 1) {
    work(0, batch);
    return;
  }
  std::mutex mu;
  std::condition_variable cv;
  int64_t pending = nt - 1;
  const int64_t per = (groups + nt - 1) / nt * kLanes;
  for (int64_t t = 0; t + 1 < nt; ++t) {
    const int64_t lo = std::min(batch, t * per), hi = std::min(batch, lo + per);
    pool.Schedule([&, lo, hi] {
      if (lo < hi) work(lo, hi);
      std::lock_guard<std::mutex> g(mu);
      if (--pending == 0) cv.notify_one();
    });
  }
  const int64_t lo = std::min(batch, (nt - 1) * per);
  if (lo < batch) work(lo, batch);
  std::unique_lock<std::mutex> g(mu);
  cv.wait(g, [&] { return pending == 0; });
}

// What both kernels decode from a call: the block layout (the sizes attribute and the
// decision vector's length), the basis pattern (nz_j, nz_t) and the batch.
struct Call {
  Layout lay;
  Pattern pat;
  int64_t batch = 0, nnz = 0;
};

ffi::Error decode(const char* who, ffi::Span<const int64_t> sizes, ffi::Span<const int64_t> nz_j,
                  ffi::Span<const int64_t> nz_t, const ffi::Buffer<ffi::F64>& v, int64_t a_index,
                  Call* call) {
  auto bad = [&](const char* what) {
    return ffi::Error::InvalidArgument(std::string(who) + ": " + what);
  };
  Layout& lay = call->lay;
  for (int64_t k : sizes) {
    if (k < 1 || k > kMaxK) return bad("a block size outside 1..16");
    lay.k.push_back(static_cast<int>(k));
    lay.off.push_back(lay.T);
    lay.T += static_cast<int>(k * k);
    lay.nu += static_cast<int>(k);
  }
  const auto vd = v.dimensions();
  const int64_t n = vd.size() ? vd.back() : 0;
  if (n < 1 || n > kMaxN) return bad("decision vector length outside 1..32");
  lay.N = static_cast<int>(n);
  if (a_index < 0 || a_index >= lay.N) return bad("a_index outside the decision vector");
  if (nz_t.size() != nz_j.size()) return bad("nz_j and nz_t differ in length");
  for (size_t e = 0; e < nz_j.size(); ++e)
    if (nz_j[e] < 0 || nz_j[e] >= lay.N || nz_t[e] < 0 || nz_t[e] >= lay.T)
      return bad("a basis entry outside (N, T)");
  call->nnz = static_cast<int64_t>(nz_j.size());
  call->pat = make_pattern(lay, nz_j.begin(), nz_t.begin(), call->nnz);
  call->batch = static_cast<int64_t>(v.element_count()) / lay.N;
  return ffi::Error::Success();
}

// Every operand holds `per` values per instance of the batch.
ffi::Error check_sizes(const char* who, int64_t batch,
                       std::initializer_list<std::pair<size_t, int64_t>> operands) {
  for (const auto& [count, per] : operands)
    if (static_cast<int64_t>(count) != batch * per)
      return ffi::Error::InvalidArgument(std::string(who) +
                                         ": operand sizes do not match the blocks");
  return ffi::Error::Success();
}

ffi::Error TrackNewtonImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F64> F0,
                           ffi::Buffer<ffi::F64> Fz, ffi::Buffer<ffi::F64> v_in,
                           ffi::Buffer<ffi::F64> S_in, ffi::Buffer<ffi::F64> Z_in,
                           ffi::Buffer<ffi::S32> ok_in, ffi::Span<const int64_t> sizes,
                           ffi::Span<const int64_t> nz_j, ffi::Span<const int64_t> nz_t,
                           int64_t count, int64_t a_index, int64_t bisect, double gap_target,
                           double step_frac, double margin, int64_t threads,
                           ffi::ResultBuffer<ffi::F64> v, ffi::ResultBuffer<ffi::F64> S,
                           ffi::ResultBuffer<ffi::F64> Z, ffi::ResultBuffer<ffi::S32> ok,
                           ffi::ResultBuffer<ffi::F64> steps, ffi::ResultBuffer<ffi::S32> pivots,
                           ffi::ResultBuffer<ffi::F64> gap, ffi::ResultBuffer<ffi::F64> rp2) {
  Call call;
  if (auto err = decode("track_newton", sizes, nz_j, nz_t, v_in, a_index, &call); err.failure())
    return err;
  const Layout& lay = call.lay;
  const int64_t batch = call.batch;
  if (auto err = check_sizes("track_newton", batch,
                             {{S_in.element_count(), lay.T}, {Z_in.element_count(), lay.T},
                              {F0.element_count(), lay.T}, {Fz.element_count(), call.nnz},
                              {ok_in.element_count(), 1}});
      err.failure())
    return err;
  if (batch == 0) return ffi::Error::Success();
  const Settings cfg{static_cast<int>(count), static_cast<int>(a_index),
                     static_cast<int>(bisect), gap_target, step_frac, margin};
  const Outputs out{v->typed_data(),     S->typed_data(),   Z->typed_data(),
                    steps->typed_data(), gap->typed_data(), rp2->typed_data(),
                    ok->typed_data(),    pivots->typed_data()};
  auto work = [&](int64_t lo, int64_t hi) {
    run_range(lay, cfg, lo, hi, F0.typed_data(), call.pat, Fz.typed_data(), call.nnz,
              v_in.typed_data(), S_in.typed_data(), Z_in.typed_data(), ok_in.typed_data(), out);
  };
  parallel(pool, batch, threads, work);
  return ffi::Error::Success();
}

ffi::Error IpmRunImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F64> F0, ffi::Buffer<ffi::F64> Fz,
                      ffi::Buffer<ffi::F64> v, ffi::Buffer<ffi::F64> S, ffi::Buffer<ffi::F64> Z,
                      ffi::Buffer<ffi::F64> info, ffi::Buffer<ffi::F64> snap_v,
                      ffi::Buffer<ffi::F64> snap_Z, ffi::Buffer<ffi::S32> done,
                      ffi::Buffer<ffi::S32> converged, ffi::Buffer<ffi::S32> infeasible,
                      ffi::Buffer<ffi::S32> warm, ffi::Buffer<ffi::S32> it,
                      ffi::Buffer<ffi::S32> snap_ok, ffi::Span<const int64_t> sizes,
                      ffi::Span<const int64_t> nz_j, ffi::Span<const int64_t> nz_t,
                      int64_t max_iter, int64_t budget, int64_t a_index, int64_t bisect,
                      int64_t bisect_pred, double gap_tol, double feas_tol, double dual_tol,
                      double inf_tol, double step_frac, double warm_gap, int64_t threads,
                      ffi::ResultBuffer<ffi::F64> v_o, ffi::ResultBuffer<ffi::F64> S_o,
                      ffi::ResultBuffer<ffi::F64> Z_o, ffi::ResultBuffer<ffi::F64> info_o,
                      ffi::ResultBuffer<ffi::F64> snap_v_o, ffi::ResultBuffer<ffi::F64> snap_Z_o,
                      ffi::ResultBuffer<ffi::S32> done_o, ffi::ResultBuffer<ffi::S32> conv_o,
                      ffi::ResultBuffer<ffi::S32> inf_o, ffi::ResultBuffer<ffi::S32> warm_o,
                      ffi::ResultBuffer<ffi::S32> it_o, ffi::ResultBuffer<ffi::S32> snap_ok_o) {
  Call call;
  if (auto err = decode("ipm_run", sizes, nz_j, nz_t, v, a_index, &call); err.failure())
    return err;
  const Layout& lay = call.lay;
  const int64_t batch = call.batch;
  if (auto err = check_sizes("ipm_run", batch,
                             {{S.element_count(), lay.T}, {Z.element_count(), lay.T},
                              {snap_Z.element_count(), lay.T}, {F0.element_count(), lay.T},
                              {Fz.element_count(), call.nnz}, {info.element_count(), 3},
                              {snap_v.element_count(), lay.N}, {done.element_count(), 1},
                              {converged.element_count(), 1}, {infeasible.element_count(), 1},
                              {warm.element_count(), 1}, {it.element_count(), 1},
                              {snap_ok.element_count(), 1}});
      err.failure())
    return err;
  if (batch == 0) return ffi::Error::Success();
  const IPMSettings cfg{static_cast<int>(max_iter), static_cast<int>(budget),
                        static_cast<int>(a_index), static_cast<int>(bisect),
                        static_cast<int>(bisect_pred), gap_tol, feas_tol, dual_tol, inf_tol,
                        step_frac, warm_gap};
  const IPMIO in{const_cast<double*>(v.typed_data()), const_cast<double*>(S.typed_data()),
                 const_cast<double*>(Z.typed_data()), const_cast<double*>(info.typed_data()),
                 const_cast<double*>(snap_v.typed_data()), const_cast<double*>(snap_Z.typed_data()),
                 const_cast<int32_t*>(done.typed_data()), const_cast<int32_t*>(converged.typed_data()),
                 const_cast<int32_t*>(infeasible.typed_data()), const_cast<int32_t*>(warm.typed_data()),
                 const_cast<int32_t*>(it.typed_data()), const_cast<int32_t*>(snap_ok.typed_data())};
  const IPMIO out{v_o->typed_data(), S_o->typed_data(), Z_o->typed_data(), info_o->typed_data(),
                  snap_v_o->typed_data(), snap_Z_o->typed_data(), done_o->typed_data(),
                  conv_o->typed_data(), inf_o->typed_data(), warm_o->typed_data(),
                  it_o->typed_data(), snap_ok_o->typed_data()};
  parallel(pool, batch, threads, [&](int64_t lo, int64_t hi) {
    ipm_run_range(lay, cfg, lo, hi, F0.typed_data(), call.pat, Fz.typed_data(), call.nnz, in,
                  out);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(HmcTrackNewton, TrackNewtonImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // F0
                                  .Arg<ffi::Buffer<ffi::F64>>()  // Fz at (nz_j, nz_t)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // v
                                  .Arg<ffi::Buffer<ffi::F64>>()  // S
                                  .Arg<ffi::Buffer<ffi::F64>>()  // Z
                                  .Arg<ffi::Buffer<ffi::S32>>()  // ok
                                  .Attr<ffi::Span<const int64_t>>("sizes")
                                  .Attr<ffi::Span<const int64_t>>("nz_j")
                                  .Attr<ffi::Span<const int64_t>>("nz_t")
                                  .Attr<int64_t>("count")
                                  .Attr<int64_t>("a_index")
                                  .Attr<int64_t>("bisect")
                                  .Attr<double>("gap_target")
                                  .Attr<double>("step_frac")
                                  .Attr<double>("margin")
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F64>>()   // v
                                  .Ret<ffi::Buffer<ffi::F64>>()   // S
                                  .Ret<ffi::Buffer<ffi::F64>>()   // Z
                                  .Ret<ffi::Buffer<ffi::S32>>()   // ok
                                  .Ret<ffi::Buffer<ffi::F64>>()   // steps
                                  .Ret<ffi::Buffer<ffi::S32>>()   // pivots
                                  .Ret<ffi::Buffer<ffi::F64>>()   // gap
                                  .Ret<ffi::Buffer<ffi::F64>>());  // rp2

XLA_FFI_DEFINE_HANDLER_SYMBOL(HmcIpmRun, IpmRunImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // F0
                                  .Arg<ffi::Buffer<ffi::F64>>()  // Fz
                                  .Arg<ffi::Buffer<ffi::F64>>()  // v
                                  .Arg<ffi::Buffer<ffi::F64>>()  // S
                                  .Arg<ffi::Buffer<ffi::F64>>()  // Z
                                  .Arg<ffi::Buffer<ffi::F64>>()  // info
                                  .Arg<ffi::Buffer<ffi::F64>>()  // snap_v
                                  .Arg<ffi::Buffer<ffi::F64>>()  // snap_Z
                                  .Arg<ffi::Buffer<ffi::S32>>()  // done
                                  .Arg<ffi::Buffer<ffi::S32>>()  // converged
                                  .Arg<ffi::Buffer<ffi::S32>>()  // infeasible
                                  .Arg<ffi::Buffer<ffi::S32>>()  // warm
                                  .Arg<ffi::Buffer<ffi::S32>>()  // it
                                  .Arg<ffi::Buffer<ffi::S32>>()  // snap_ok
                                  .Attr<ffi::Span<const int64_t>>("sizes")
                                  .Attr<ffi::Span<const int64_t>>("nz_j")
                                  .Attr<ffi::Span<const int64_t>>("nz_t")
                                  .Attr<int64_t>("max_iter")
                                  .Attr<int64_t>("budget")
                                  .Attr<int64_t>("a_index")
                                  .Attr<int64_t>("bisect")
                                  .Attr<int64_t>("bisect_pred")
                                  .Attr<double>("gap_tol")
                                  .Attr<double>("feas_tol")
                                  .Attr<double>("dual_tol")
                                  .Attr<double>("inf_tol")
                                  .Attr<double>("step_frac")
                                  .Attr<double>("warm_gap")
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F64>>()   // v
                                  .Ret<ffi::Buffer<ffi::F64>>()   // S
                                  .Ret<ffi::Buffer<ffi::F64>>()   // Z
                                  .Ret<ffi::Buffer<ffi::F64>>()   // info
                                  .Ret<ffi::Buffer<ffi::F64>>()   // snap_v
                                  .Ret<ffi::Buffer<ffi::F64>>()   // snap_Z
                                  .Ret<ffi::Buffer<ffi::S32>>()   // done
                                  .Ret<ffi::Buffer<ffi::S32>>()   // converged
                                  .Ret<ffi::Buffer<ffi::S32>>()   // infeasible
                                  .Ret<ffi::Buffer<ffi::S32>>()   // warm
                                  .Ret<ffi::Buffer<ffi::S32>>()   // it
                                  .Ret<ffi::Buffer<ffi::S32>>());  // snap_ok
