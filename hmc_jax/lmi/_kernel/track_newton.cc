// XLA FFI binding of the tracking step's Newton iterations (track_newton.h): the
// instances (every leading axis of the operands) are split over XLA's intra-op pool.
#include <condition_variable>
#include <mutex>

#include "track_newton.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using namespace hmc_track;

namespace {

ffi::Error TrackNewtonImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F64> F0,
                           ffi::Buffer<ffi::F64> Fz, ffi::Buffer<ffi::F64> v_in,
                           ffi::Buffer<ffi::F64> S_in, ffi::Buffer<ffi::F64> Z_in,
                           ffi::Buffer<ffi::S32> ok_in, ffi::Span<const int64_t> sizes,
                           int64_t count, int64_t a_index, int64_t bisect, double gap_target,
                           double step_frac, double margin, int64_t threads,
                           ffi::ResultBuffer<ffi::F64> v, ffi::ResultBuffer<ffi::F64> S,
                           ffi::ResultBuffer<ffi::F64> Z, ffi::ResultBuffer<ffi::S32> ok,
                           ffi::ResultBuffer<ffi::F64> steps, ffi::ResultBuffer<ffi::S32> pivots,
                           ffi::ResultBuffer<ffi::F64> gap, ffi::ResultBuffer<ffi::F64> rp2) {
  Layout lay;
  for (int64_t k : sizes) {
    if (k < 1 || k > kMaxK)
      return ffi::Error::InvalidArgument("track_newton: a block size outside 1..16");
    lay.k.push_back(static_cast<int>(k));
    lay.off.push_back(lay.T);
    lay.T += static_cast<int>(k * k);
    lay.nu += static_cast<int>(k);
  }
  const auto vd = v_in.dimensions();
  lay.N = vd.size() ? static_cast<int>(vd.back()) : 0;
  if (lay.N < 1 || lay.N > kMaxN)
    return ffi::Error::InvalidArgument("track_newton: decision vector length outside 1..32");
  if (a_index < 0 || a_index >= lay.N)
    return ffi::Error::InvalidArgument("track_newton: a_index outside the decision vector");
  const int64_t batch = static_cast<int64_t>(v_in.element_count()) / lay.N;
  if (static_cast<int64_t>(S_in.element_count()) != batch * lay.T ||
      static_cast<int64_t>(Z_in.element_count()) != batch * lay.T ||
      static_cast<int64_t>(F0.element_count()) != batch * lay.T ||
      static_cast<int64_t>(Fz.element_count()) != batch * lay.N * lay.T ||
      static_cast<int64_t>(ok_in.element_count()) != batch)
    return ffi::Error::InvalidArgument("track_newton: operand sizes do not match the blocks");
  if (batch == 0) return ffi::Error::Success();
  const Settings cfg{static_cast<int>(count), static_cast<int>(a_index),
                     static_cast<int>(bisect), gap_target, step_frac, margin};
  const Outputs out{v->typed_data(),     S->typed_data(),   Z->typed_data(),
                    steps->typed_data(), gap->typed_data(), rp2->typed_data(),
                    ok->typed_data(),    pivots->typed_data()};
  auto work = [&](int64_t lo, int64_t hi) {
    run_range(lay, cfg, lo, hi, F0.typed_data(), Fz.typed_data(), v_in.typed_data(),
              S_in.typed_data(), Z_in.typed_data(), ok_in.typed_data(), out);
  };
  // threads ≤ 0: as many as XLA's intra-op pool has; chunks of whole lane groups
  const int64_t groups = (batch + kLanes - 1) / kLanes;
  int64_t nt = threads > 0 ? threads : pool.num_threads();
  nt = std::min<int64_t>(std::max<int64_t>(nt, 1), groups);
  if (nt <= 1) {
    work(0, batch);
    return ffi::Error::Success();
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
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(HmcTrackNewton, TrackNewtonImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // F0
                                  .Arg<ffi::Buffer<ffi::F64>>()  // Fz
                                  .Arg<ffi::Buffer<ffi::F64>>()  // v
                                  .Arg<ffi::Buffer<ffi::F64>>()  // S
                                  .Arg<ffi::Buffer<ffi::F64>>()  // Z
                                  .Arg<ffi::Buffer<ffi::S32>>()  // ok
                                  .Attr<ffi::Span<const int64_t>>("sizes")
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
