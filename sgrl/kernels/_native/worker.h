// The one thread on which every sgrl native kernel runs (sgrl/onednn.py).
//
// oneDNN's convolutions and sgrl's pools each spread over every core with OpenMP, and
// XLA issues them from several threads of its own (the online and the target
// network's forward, the seeds of a vmapped update). Run on XLA's threads, each
// caller became the master of its own OpenMP team, and an idle team's threads spun
// while another computed (5 vmapped seeds ran at 0.85 × the same updates in turn;
// experiments.bench_learner's seed rows). On this one thread only one team exists.

#ifndef SGRL_NATIVE_WORKER_H_
#define SGRL_NATIVE_WORKER_H_

#include <condition_variable>
#include <deque>
#include <functional>
#include <future>
#include <mutex>
#include <thread>

namespace sgrl {

class Worker {
 public:
  Worker() : thread_([this] { Loop(); }) {}
  ~Worker() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    cv_.notify_all();
    thread_.join();
  }
  // Runs `job` on the worker thread and returns when it is done.
  void Run(const std::function<void()>& job) {
    std::promise<void> done;
    auto finished = done.get_future();
    {
      std::lock_guard<std::mutex> lock(mu_);
      jobs_.push_back([&] { job(); done.set_value(); });
    }
    cv_.notify_one();
    finished.wait();
  }

 private:
  void Loop() {
    for (;;) {
      std::function<void()> job;
      {
        std::unique_lock<std::mutex> lock(mu_);
        cv_.wait(lock, [this] { return stop_ || !jobs_.empty(); });
        if (stop_ && jobs_.empty()) return;
        job = std::move(jobs_.front());
        jobs_.pop_front();
      }
      job();
    }
  }
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> jobs_;
  bool stop_ = false;
  std::thread thread_;
};

// One worker per process, shared by every translation unit of the library (an inline
// function's static is one object), and never destroyed: XLA may call at exit.
inline Worker& TheWorker() {
  static Worker* worker = new Worker();
  return *worker;
}

}  // namespace sgrl

#endif  // SGRL_NATIVE_WORKER_H_
