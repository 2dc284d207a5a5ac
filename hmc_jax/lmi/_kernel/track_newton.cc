// XLA FFI bindings of the LMI kernels (track_newton.h): the tracking step's Newton
// iterations (HmcTrackNewton) and the solve's predictor-corrector loop (HmcIpmRun). The
// instances (every leading axis of the operands) are split over XLA's intra-op pool.
#include <condition_variable>
#include <mutex>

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

// The block layout from the sizes attribute, and the decision vector's length.
ffi::Error layout(ffi::Span<const int64_t> sizes, int64_t n, Layout* lay) {
  for (int64_t k : sizes) {
    if (k < 1 || k > kMaxK)
      return ffi::Error::InvalidArgument("hmc kernel: a block size outside 1..16");
    lay->k.push_back(static_cast<int>(k));
    lay->off.push_back(lay->T);
    lay->T += static_cast<int>(k * k);
    lay->nu += static_cast<int>(k);
  }
  if (n < 1 || n > kMaxN)
    return ffi::Error::InvalidArgument("hmc kernel: decision vector length outside 1..32");
  lay->N = static_cast<int>(n);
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
  Layout lay;
  const auto vd = v_in.dimensions();
  if (auto err = layout(sizes, vd.size() ? vd.back() : 0, &lay); err.failure()) return err;
  if (a_index < 0 || a_index >= lay.N)
    return ffi::Error::InvalidArgument("track_newton: a_index outside the decision vector");
  const int64_t batch = static_cast<int64_t>(v_in.element_count()) / lay.N;
  if (static_cast<int64_t>(S_in.element_count()) != batch * lay.T ||
      static_cast<int64_t>(Z_in.element_count()) != batch * lay.T ||
      static_cast<int64_t>(F0.element_count()) != batch * lay.T ||
      static_cast<int64_t>(Fz.element_count()) != batch * static_cast<int64_t>(nz_j.size()) ||
      nz_t.size() != nz_j.size() ||
      static_cast<int64_t>(ok_in.element_count()) != batch)
    return ffi::Error::InvalidArgument("track_newton: operand sizes do not match the blocks");
  for (size_t e = 0; e < nz_j.size(); ++e)
    if (nz_j[e] < 0 || nz_j[e] >= lay.N || nz_t[e] < 0 || nz_t[e] >= lay.T)
      return ffi::Error::InvalidArgument("track_newton: a basis entry outside (N, T)");
  const Pattern pat = make_pattern(lay, nz_j.begin(), nz_t.begin(),
                                   static_cast<int64_t>(nz_j.size()));
  if (batch == 0) return ffi::Error::Success();
  const Settings cfg{static_cast<int>(count), static_cast<int>(a_index),
                     static_cast<int>(bisect), gap_target, step_frac, margin};
  const Outputs out{v->typed_data(),     S->typed_data(),   Z->typed_data(),
                    steps->typed_data(), gap->typed_data(), rp2->typed_data(),
                    ok->typed_data(),    pivots->typed_data()};
  auto work = [&](int64_t lo, int64_t hi) {
    run_range(lay, cfg, lo, hi, F0.typed_data(), pat, Fz.typed_data(),
              static_cast<int64_t>(nz_j.size()), v_in.typed_data(),
              S_in.typed_data(), Z_in.typed_data(), ok_in.typed_data(), out);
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
                      int64_t max_iter, int64_t budget, int64_t a_index, int64_t bisect,
                      int64_t bisect_pred, double gap_tol, double feas_tol, double dual_tol,
                      double inf_tol, double step_frac, double warm_gap, int64_t threads,
                      ffi::ResultBuffer<ffi::F64> v_o, ffi::ResultBuffer<ffi::F64> S_o,
                      ffi::ResultBuffer<ffi::F64> Z_o, ffi::ResultBuffer<ffi::F64> info_o,
                      ffi::ResultBuffer<ffi::F64> snap_v_o, ffi::ResultBuffer<ffi::F64> snap_Z_o,
                      ffi::ResultBuffer<ffi::S32> done_o, ffi::ResultBuffer<ffi::S32> conv_o,
                      ffi::ResultBuffer<ffi::S32> inf_o, ffi::ResultBuffer<ffi::S32> warm_o,
                      ffi::ResultBuffer<ffi::S32> it_o, ffi::ResultBuffer<ffi::S32> snap_ok_o) {
  Layout lay;
  const auto vd = v.dimensions();
  if (auto err = layout(sizes, vd.size() ? vd.back() : 0, &lay); err.failure()) return err;
  if (a_index < 0 || a_index >= lay.N)
    return ffi::Error::InvalidArgument("ipm_run: a_index outside the decision vector");
  const int64_t batch = static_cast<int64_t>(v.element_count()) / lay.N;
  if (static_cast<int64_t>(S.element_count()) != batch * lay.T ||
      static_cast<int64_t>(Z.element_count()) != batch * lay.T ||
      static_cast<int64_t>(snap_Z.element_count()) != batch * lay.T ||
      static_cast<int64_t>(F0.element_count()) != batch * lay.T ||
      static_cast<int64_t>(Fz.element_count()) != batch * lay.N * lay.T ||
      static_cast<int64_t>(info.element_count()) != batch * 3 ||
      static_cast<int64_t>(done.element_count()) != batch)
    return ffi::Error::InvalidArgument("ipm_run: operand sizes do not match the blocks");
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
    ipm_run_range(lay, cfg, lo, hi, F0.typed_data(), Fz.typed_data(), in, out);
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
