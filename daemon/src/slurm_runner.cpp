#include "slurm_runner.h"

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <random>
#include <sstream>

#include <spdlog/spdlog.h>

#include "polarig/common/files.h"
#include "polarig/geometry/geometry.h"

namespace polarig::daemon {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

using Clock = std::chrono::steady_clock;

double unixNow() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

// One word for /bin/sh: 'it'\''s'.
std::string shellQuote(const std::string& s) {
  std::string q = "'";
  for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return q + "'";
}

std::string trimmed(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == '\r' || s.back() == ' ')) s.pop_back();
  return s;
}

// The last `n` lines of a file ("" if unreadable).
std::string lastLines(const fs::path& file, std::size_t n) {
  std::ifstream in(file);
  if (!in) return {};
  std::deque<std::string> lines;
  for (std::string line; std::getline(in, line);) {
    lines.push_back(line);
    if (lines.size() > n) lines.pop_front();
  }
  std::string out;
  for (const auto& l : lines) out += l + "\n";
  return out;
}

std::optional<json> readJsonFile(const fs::path& p) {
  std::ifstream in(p);
  if (!in) return std::nullopt;
  json j = json::parse(in, nullptr, false);
  if (j.is_discarded()) return std::nullopt;
  return j;
}

// Task states that end a task (squeue(1) "JOB STATE CODES").
const char* const kTerminal[] = {"COMPLETED", "FAILED",    "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY",
                                 "PREEMPTED", "BOOT_FAIL", "DEADLINE",  "REVOKED", "SPECIAL_EXIT"};

// Task indices "3", "0-3", "1,3", "0-7%2" (an array's pending remainder).
void addTaskIndices(const std::string& ids, const SlurmTaskState& st, std::map<int, SlurmTaskState>& tasks) {
  std::istringstream parts(ids.substr(0, ids.find('%')));
  for (std::string part; std::getline(parts, part, ',');) {
    if (part.empty() || !std::isdigit(static_cast<unsigned char>(part[0]))) continue;
    const auto dash = part.find('-');
    const int lo = std::atoi(part.c_str());
    const int hi = dash == std::string::npos ? lo : std::atoi(part.c_str() + dash + 1);
    for (int i = lo; i <= hi && i - lo < 100000; ++i) tasks[i] = st;
  }
}

// sbatch --parsable: "JOBID" or "JOBID;CLUSTER"; nullopt if it failed.
std::optional<std::string> submittedJobId(const CommandResult& r) {
  const std::string id = trimmed(r.out.substr(0, r.out.find(';')));
  if (r.exit_code != 0 || id.empty() || id.find_first_not_of("0123456789") != std::string::npos) return std::nullopt;
  return id;
}

}  // namespace

bool SlurmTaskState::terminal() const {
  return std::any_of(std::begin(kTerminal), std::end(kTerminal), [&](const char* s) { return state == s; });
}

CommandResult runCommand(const std::vector<std::string>& argv, std::chrono::milliseconds deadline,
                         const std::atomic<bool>* cancel) {
  CommandResult r;
  int out_pipe[2], err_pipe[2];
  if (::pipe2(out_pipe, O_CLOEXEC) != 0) {
    r.err = std::string("pipe: ") + std::strerror(errno);
    return r;
  }
  if (::pipe2(err_pipe, O_CLOEXEC) != 0) {
    ::close(out_pipe[0]);
    ::close(out_pipe[1]);
    r.err = std::string("pipe: ") + std::strerror(errno);
    return r;
  }
  std::vector<char*> args;
  for (const auto& a : argv) args.push_back(const_cast<char*>(a.c_str()));
  args.push_back(nullptr);
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::dup2(out_pipe[1], 1);
    ::dup2(err_pipe[1], 2);
    const int devnull = ::open("/dev/null", O_RDONLY);
    if (devnull >= 0) ::dup2(devnull, 0);
    // polarigd blocks its stop signals for sigwait; the tools must not inherit that.
    sigset_t none;
    sigemptyset(&none);
    pthread_sigmask(SIG_SETMASK, &none, nullptr);
    ::execvp(args[0], args.data());
    const char msg[] = "cannot run the command\n";
    [[maybe_unused]] const ssize_t n = ::write(2, msg, sizeof msg - 1);
    _exit(127);
  }
  ::close(out_pipe[1]);
  ::close(err_pipe[1]);
  if (pid < 0) {
    ::close(out_pipe[0]);
    ::close(err_pipe[0]);
    r.err = std::string("fork: ") + std::strerror(errno);
    return r;
  }
  const auto until = Clock::now() + deadline;
  pollfd fds[2] = {{out_pipe[0], POLLIN, 0}, {err_pipe[0], POLLIN, 0}};
  int open_fds = 2;
  char buf[4096];
  while (open_fds > 0) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(until - Clock::now()).count();
    if (left <= 0 || (cancel && cancel->load())) {
      r.timed_out = true;
      ::kill(pid, SIGKILL);
      break;
    }
    // Slices, so a cancel (shutdown) is seen within 200 ms.
    if (::poll(fds, 2, static_cast<int>(std::min<long>(left, 200))) < 0 && errno != EINTR) break;
    for (int i = 0; i < 2; ++i) {
      if (fds[i].fd < 0 || !(fds[i].revents & (POLLIN | POLLHUP | POLLERR))) continue;
      const ssize_t n = ::read(fds[i].fd, buf, sizeof buf);
      if (n > 0) {
        (i == 0 ? r.out : r.err).append(buf, static_cast<std::size_t>(n));
      } else if (n == 0 || errno != EINTR) {
        ::close(fds[i].fd);
        fds[i].fd = -1;
        --open_fds;
      }
    }
  }
  for (auto& f : fds)
    if (f.fd >= 0) ::close(f.fd);
  int status = 0;
  while (::waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  if (!r.timed_out) r.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  return r;
}

std::map<int, SlurmTaskState> parseScontrolJobs(const std::string& text) {
  std::map<int, SlurmTaskState> tasks;
  std::istringstream lines(text);
  for (std::string line; std::getline(lines, line);) {
    std::map<std::string, std::string> kv;
    std::istringstream words(line);
    for (std::string w; words >> w;)
      if (auto eq = w.find('='); eq != std::string::npos) kv.emplace(w.substr(0, eq), w.substr(eq + 1));
    if (!kv.count("JobState")) continue;
    SlurmTaskState st;
    st.state = kv["JobState"];
    if (auto e = kv.find("ExitCode"); e != kv.end()) st.exit_code = std::atoi(e->second.c_str());
    // A job that is not an array (the geometry job) is index 0.
    addTaskIndices(kv.count("ArrayTaskId") ? kv["ArrayTaskId"] : "0", st, tasks);
  }
  return tasks;
}

std::map<int, SlurmTaskState> parseSacctJobs(const std::string& text) {
  std::map<int, SlurmTaskState> tasks;
  std::istringstream lines(text);
  for (std::string line; std::getline(lines, line);) {
    // "123_4|COMPLETED|0:0", "123|FAILED|1:0", "123_[5-7]|PENDING|0:0";
    // a state may read "CANCELLED by 0".
    std::istringstream f(line);
    std::string jid, state, exit;
    if (!std::getline(f, jid, '|') || !std::getline(f, state, '|')) continue;
    std::getline(f, exit, '|');
    jid = trimmed(jid);
    if (jid.empty() || jid.find('.') != std::string::npos) continue;  // a job step (123_4.batch)
    SlurmTaskState st;
    st.state = state.substr(0, state.find(' '));
    st.exit_code = std::atoi(exit.c_str());
    const auto us = jid.find('_');
    if (us == std::string::npos) {
      tasks[0] = st;
      continue;
    }
    std::string ids = jid.substr(us + 1);
    if (!ids.empty() && ids.front() == '[') ids = ids.substr(1, ids.find(']') - 1);
    addTaskIndices(ids, st, tasks);
  }
  return tasks;
}

std::vector<std::string> reconstructFlags(const config::RigConfig& cfg) {
  std::vector<std::string> flags;
  // fmt's "{}" is the shortest text that reads back as the same double.
  if (cfg.diffuse_normal_sigma_px) flags.insert(flags.end(), {"--diffuse-sigma", fmt::format("{}", *cfg.diffuse_normal_sigma_px)});
  if (cfg.specular_normal_sigma_px)
    flags.insert(flags.end(), {"--specular-sigma", fmt::format("{}", *cfg.specular_normal_sigma_px)});
  return flags;
}

SlurmRunner::SlurmRunner(config::SlurmOptions options, fs::path storage_root, std::vector<std::string> cli_flags,
                         std::size_t queue_bound, Publish publish, RecordQc record_qc)
    : options_(std::move(options)), storage_root_(std::move(storage_root)), cli_flags_(std::move(cli_flags)),
      bound_(queue_bound), publish_(std::move(publish)), record_qc_(std::move(record_qc)) {}

SlurmRunner::~SlurmRunner() { stop(); }

void SlurmRunner::start() {
  std::lock_guard<std::mutex> g(mutex_);
  if (!thread_.joinable() && !stopping_) thread_ = std::thread([this] { run(); });
}

void SlurmRunner::stop() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    stopping_ = true;
    cancel_ = true;
    cv_.notify_all();
  }
  if (thread_.joinable()) thread_.join();
}

std::string SlurmRunner::tool(const std::string& name) const {
  return options_.bin_dir.empty() ? name : (fs::path(options_.bin_dir) / name).string();
}

void SlurmRunner::submit(const std::string& take_id, const fs::path& take_dir) {
  Take t;
  t.take_id = take_id;
  t.dir = take_dir;
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (!stopping_ && incoming_.size() < bound_) {
      incoming_.push_back(std::move(t));
      cv_.notify_all();
      return;
    }
    ++skipped_;
  }
  spdlog::warn("[{}] reconstruction skipped: {} takes already wait to be submitted to Slurm", take_id, bound_);
  if (record_qc_) record_qc_(take_id, take_dir, {{"state", "skipped"}, {"reason", "backlog_full"}, {"runner", "slurm"}});
  publish_("reconstruction.failed",
           {{"take_id", take_id}, {"path", take_dir.string()}, {"reason", "backlog_full"}, {"runner", "slurm"},
            {"message", "reconstruction is behind; run polarig reconstruct " + take_dir.string() + " later"}});
}

json SlurmRunner::counters() const {
  std::lock_guard<std::mutex> g(mutex_);
  json c = {{"reconstructions_waiting", incoming_.size() + following_},
            {"reconstructions_completed", completed_},
            {"reconstructions_failed", failed_},
            {"reconstructions_skipped", skipped_},
            {"slurm_jobs_submitted", jobs_submitted_},
            {"slurm_retries", retries_},
            {"slurm_takes_resumed", resumed_},
            {"slurm_geometry_jobs", geometry_jobs_},
            {"slurm_geometry_failed", geometry_failed_},
            {"slurm_takes_already_followed", duplicates_}};
  if (probed_) c["slurm_storage_shared"] = !storage_problem_.has_value();
  return c;
}

void SlurmRunner::probeStorage() {
  // A marker only this polarigd knows, read back by a job on a node: the
  // same path with the same contents is the same (shared) directory.
  std::random_device rd;
  const std::string token = std::to_string(rd()) + std::to_string(rd());
  const fs::path marker = storage_root_ / (".polarig-probe-" + token);
  std::optional<std::string> problem;
  if (Status st = writeFileAtomic(marker, token + "\n", false); !st) {
    problem = "cannot write the probe marker " + marker.string() + ": " + st.error().message;
  } else {
    const std::string script = "test -d " + shellQuote(storage_root_.string()) + " || exit 3; test \"$(cat " +
                               shellQuote(marker.string()) + " 2>/dev/null)\" = " + shellQuote(token) +
                               " || exit 4; exit 0";
    std::vector<std::string> argv = {tool("sbatch"), "--wait", "--parsable", "--job-name=polarig-storage-probe",
                                     "--output=/dev/null", "--chdir=/", "--time=00:05:00", "--ntasks=1"};
    if (!options_.partition.empty()) argv.push_back("--partition=" + options_.partition);
    if (!options_.account.empty()) argv.push_back("--account=" + options_.account);
    for (const auto& a : options_.extra_args) argv.push_back(a);
    argv.push_back("--wrap=" + script);
    const auto t0 = Clock::now();
    CommandResult r =
        runCommand(argv, std::chrono::milliseconds(static_cast<long>(options_.probe_timeout_s * 1000)), &cancel_);
    const double s = std::chrono::duration<double>(Clock::now() - t0).count();
    if (r.timed_out)
      problem = "the storage probe job did not end within " + std::to_string(options_.probe_timeout_s) +
                " s (is the cluster up? " + trimmed(r.err) + ")";
    else if (r.exit_code == 3)
      problem = "the storage root " + storage_root_.string() + " does not exist on the cluster's nodes";
    else if (r.exit_code == 4)
      problem = "the storage root " + storage_root_.string() +
                " on the cluster's nodes is another directory (the probe marker is not there): share it (NFS)";
    else if (r.exit_code != 0)
      problem = "the storage probe job failed (sbatch exit " + std::to_string(r.exit_code) + "): " + trimmed(r.err);
    else
      spdlog::info("slurm: storage root {} is shared with the cluster (probe job {} in {:.1f} s)",
                   storage_root_.string(), trimmed(r.out), s);
  }
  std::error_code ec;
  fs::remove(marker, ec);
  if (problem) spdlog::error("slurm: {}; takes are not reconstructed on the cluster", *problem);
  std::lock_guard<std::mutex> g(mutex_);
  storage_problem_ = problem;
  probed_ = true;
}

void SlurmRunner::resumeTakes() {
  // Layout: ROOT/<subject>/<session>/takes/<take>/take.json (SESSION_FORMAT.md).
  std::error_code ec;
  if (!fs::is_directory(storage_root_, ec)) return;
  std::vector<Take> found;
  for (fs::recursive_directory_iterator it(storage_root_, fs::directory_options::skip_permission_denied, ec), end;
       it != end; it.increment(ec)) {
    if (ec) break;
    // Into the take directories (depth 3), not their frames/ and recon/.
    if (it.depth() >= 4 && it->is_directory(ec)) it.disable_recursion_pending();
    if (it.depth() != 4 || it->path().filename() != "take.json") continue;
    auto m = readJsonFile(it->path());
    if (!m || !m->contains("qc") || !(*m)["qc"].is_object()) continue;
    const json& qc = (*m)["qc"];
    if (qc.value("runner", "") != "slurm" || qc.value("state", "") != "pending") continue;
    Take t;
    t.take_id = m->value("take_id", it->path().parent_path().filename().string());
    t.dir = it->path().parent_path();
    t.cameras = qc.value("cameras", std::vector<std::string>{});
    t.attempts = qc.value("attempts", std::map<std::string, int>{});
    t.done = qc.value("done", std::vector<std::string>{});
    t.job_ids = qc.value("job_ids", std::vector<std::string>{});
    t.job_id = qc.value("job_id", std::string());
    t.indices = qc.value("indices", std::vector<int>{});
    t.started_unix = qc.value("submitted_unix", unixNow());
    t.geometry_phase = qc.value("phase", "maps") == "geometry";
    t.maps_seconds = qc.value("maps_seconds", 0.0);
    t.geometry_job_id = qc.value("geometry_job_id", std::string());
    t.geometry_job_ids = qc.value("geometry_job_ids", std::vector<std::string>{});
    t.geometry_attempts = qc.value("geometry_attempts", 0);
    t.geometry_submitted_unix = qc.value("geometry_submitted_unix", 0.0);
    found.push_back(std::move(t));
  }
  for (auto& t : found) {
    const std::string& job = t.geometry_phase ? t.geometry_job_id : t.job_id;
    spdlog::info("[{}] slurm: following {}job {} again (from take.json)", t.take_id,
                 t.geometry_phase ? "the geometry " : "", job.empty() ? "(none yet)" : job);
    std::lock_guard<std::mutex> g(mutex_);
    ++resumed_;
    incoming_.push_front(std::move(t));
  }
}

void SlurmRunner::recordPending(const Take& t) {
  if (!record_qc_) return;
  record_qc_(t.take_id, t.dir,
             {{"state", "pending"}, {"runner", "slurm"}, {"cameras", t.cameras}, {"attempts", t.attempts},
              {"done", t.done}, {"job_ids", t.job_ids}, {"job_id", t.job_id}, {"indices", t.indices},
              {"submitted_unix", t.started_unix}, {"phase", t.geometry_phase ? "geometry" : "maps"},
              {"maps_seconds", t.maps_seconds}, {"geometry_job_id", t.geometry_job_id},
              {"geometry_job_ids", t.geometry_job_ids}, {"geometry_attempts", t.geometry_attempts},
              {"geometry_submitted_unix", t.geometry_submitted_unix}});
}

std::vector<std::string> SlurmRunner::sbatchArgs(const Take& t, const std::string& job_name,
                                                 const std::string& output) const {
  std::vector<std::string> argv = {tool("sbatch"), "--parsable", "--job-name=" + job_name, "--output=" + output,
                                   "--chdir=" + t.dir.string(), "--ntasks=1",
                                   "--cpus-per-task=" + std::to_string(options_.cpus_per_task),
                                   "--time=" + options_.time_limit};
  if (!options_.partition.empty()) argv.push_back("--partition=" + options_.partition);
  if (!options_.account.empty()) argv.push_back("--account=" + options_.account);
  if (!options_.mem.empty()) argv.push_back("--mem=" + options_.mem);
  for (const auto& a : options_.extra_args) argv.push_back(a);
  return argv;
}

void SlurmRunner::submitTake(Take& t, const std::vector<int>& indices) {
  const fs::path logs = t.dir / "recon-jobs";
  std::error_code ec;
  fs::create_directories(logs, ec);
  // The task's camera by its array index; sh has no arrays, `set --` does.
  std::string cams;
  for (const auto& c : t.cameras) cams += " " + shellQuote(c);
  std::string flags;
  for (const auto& f : cli_flags_) flags += " " + shellQuote(f);
  const std::string script = "set --" + cams + "; shift \"$SLURM_ARRAY_TASK_ID\"; exec " +
                             shellQuote(options_.polarig_command) + " reconstruct " + shellQuote(t.dir.string()) +
                             " --camera \"$1\" --threads " + std::to_string(options_.cpus_per_task) + flags;
  std::string array;
  for (int i : indices) array += (array.empty() ? "" : ",") + std::to_string(i);
  std::vector<std::string> argv =
      sbatchArgs(t, "polarig-recon-" + t.take_id, (logs / "%A_%a.log").string());
  argv.insert(argv.begin() + 2, "--array=" + array);
  argv.push_back("--wrap=" + script);
  CommandResult r = runCommand(argv, std::chrono::seconds(60), &cancel_);
  if (cancel_) {  // shutdown: the next polarigd submits it (qc stays pending)
    t.job_id.clear();
    recordPending(t);
    return;
  }
  const std::optional<std::string> submitted = submittedJobId(r);
  if (!submitted) {
    t.job_id.clear();
    fail(t, "submit_failed",
         "sbatch failed" + std::string(r.timed_out ? " (no answer in 60 s)" : "") + ": " + trimmed(r.err + r.out));
    return;
  }
  const std::string& id = *submitted;
  t.job_id = id;
  t.indices = indices;
  t.job_ids.push_back(id);
  for (int i : indices) ++t.attempts[t.cameras[static_cast<std::size_t>(i)]];
  {
    std::lock_guard<std::mutex> g(mutex_);
    ++jobs_submitted_;
  }
  spdlog::info("[{}] slurm: job array {} submitted ({} tasks: {})", t.take_id, id, indices.size(), array);
  recordPending(t);
}

std::optional<std::map<int, SlurmTaskState>> SlurmRunner::jobStates(const std::string& job_id) {
  CommandResult r = runCommand({tool("scontrol"), "show", "job", "-o", job_id}, std::chrono::seconds(30), &cancel_);
  if (r.exit_code == 0) {
    auto tasks = parseScontrolJobs(r.out);
    if (!tasks.empty()) return tasks;
  }
  // Gone from slurmctld's memory (MinJobAge): ask the accounting database.
  CommandResult a = runCommand({tool("sacct"), "-n", "-P", "-X", "-j", job_id, "-o", "JobID,State,ExitCode"},
                               std::chrono::seconds(30), &cancel_);
  if (a.exit_code == 0) {
    auto tasks = parseSacctJobs(a.out);
    if (!tasks.empty()) return tasks;
  }
  return std::nullopt;
}

std::string SlurmRunner::logTail(const Take& t, const std::string& job_id, int index) const {
  return lastLines(t.dir / "recon-jobs" / (job_id + "_" + std::to_string(index) + ".log"), 10);
}

namespace {

// The maps' outcome from each camera's recon.json, shaped like the local
// runner's (reconstructTake's outputs and metrics); false with `problem`
// when a camera's recon.json is unreadable.
bool readMaps(const fs::path& take_dir, const std::vector<std::string>& cameras, json& outputs, json& metrics,
              std::string& problem) {
  metrics = {{"cameras", json::object()}, {"retake_advised", false}, {"reasons", json::array()},
             {"motion_score", nullptr}};
  outputs = json::object();
  for (const auto& cam : cameras) {
    const fs::path dir = take_dir / "recon" / cam;
    auto info = readJsonFile(dir / "recon.json");
    if (!info || !info->is_object()) {
      problem = (dir / "recon.json").string() + " is unreadable";
      return false;
    }
    const json m = info->value("metrics", json::object());
    metrics["cameras"][cam] = m;
    if (m.value("retake_advised", false)) {
      metrics["retake_advised"] = true;
      const json reasons = m.value("reasons", json::array());
      for (const auto& r : reasons) metrics["reasons"].push_back(cam + ": " + r.get<std::string>());
    }
    if (m.contains("motion") && m["motion"].contains("score") && m["motion"]["score"].is_number()) {
      const double s = m["motion"]["score"].get<double>();
      if (metrics["motion_score"].is_null() || s > metrics["motion_score"].get<double>()) metrics["motion_score"] = s;
    }
    json out = {{"dir", dir.string()}};
    const json files = info->value("outputs", json::object());
    for (const auto& [key, name] : files.items())
      if (name.is_string()) out[key] = (dir / name.get<std::string>()).string();
    outputs[cam] = out;
  }
  return true;
}

// Why a geometry job failed, in polarig's own words when its log has them
// ("polarig: reconstruct: geometry: <why>"), else the scheduler's.
std::string geometryFailure(const std::string& log_tail, const std::string& job_id, const SlurmTaskState& st) {
  std::string why;
  std::istringstream lines(log_tail);
  for (std::string line; std::getline(lines, line);) {
    for (const char* prefix : {"polarig: reconstruct: geometry: ", "polarig: reconstruct: "})
      if (line.rfind(prefix, 0) == 0) {
        why = line.substr(std::strlen(prefix));
        break;
      }
  }
  const std::string where = "geometry job " + job_id + " " + st.state + ", exit " + std::to_string(st.exit_code);
  return why.empty() ? where : why + " (" + where + ")";
}

}  // namespace

void SlurmRunner::poll(Take& t, bool& finished) {
  finished = false;
  std::error_code ec;
  if (!fs::exists(t.dir / "take.json", ec)) {
    // Deleted: nobody wants these maps any more.
    const std::string& job = t.geometry_phase ? t.geometry_job_id : t.job_id;
    if (!job.empty()) runCommand({tool("scancel"), job}, std::chrono::seconds(30));
    spdlog::warn("[{}] slurm: the take was deleted; job {} cancelled", t.take_id, job);
    {
      std::lock_guard<std::mutex> g(mutex_);
      ++skipped_;
    }
    json ids = t.job_ids;
    for (const auto& j : t.geometry_job_ids) ids.push_back(j);
    publish_("reconstruction.failed", {{"take_id", t.take_id}, {"path", t.dir.string()}, {"reason", "take_deleted"},
                                       {"runner", "slurm"}, {"job_ids", ids},
                                       {"message", "the take was deleted; its Slurm jobs were cancelled"}});
    finished = true;
    return;
  }
  if (t.geometry_phase) return pollGeometry(t, finished);
  if (t.job_id.empty()) {  // resumed before its first submission
    std::vector<int> all;
    for (std::size_t i = 0; i < t.cameras.size(); ++i) all.push_back(static_cast<int>(i));
    submitTake(t, all);
    finished = t.job_id.empty();
    return;
  }
  auto states = jobStates(t.job_id);
  if (cancel_) return;  // shutdown cut the query short: decide nothing
  std::vector<int> failed;
  std::string failures;
  for (int i : t.indices) {
    const std::string& cam = t.cameras[static_cast<std::size_t>(i)];
    std::optional<SlurmTaskState> st;
    if (states && states->count(i)) st = states->at(i);
    if (!st) {
      // The scheduler no longer knows the job: the take's files say whether
      // the camera was made (recon.json newer than the submission).
      const fs::path rj = t.dir / "recon" / cam / "recon.json";
      auto mtime = fs::last_write_time(rj, ec);
      const bool made = !ec && std::chrono::duration<double>(std::chrono::file_clock::to_sys(mtime).time_since_epoch())
                                       .count() >= t.started_unix - 1;
      st = SlurmTaskState{made ? "COMPLETED" : "FAILED", made ? 0 : 1};
    }
    if (!st->terminal()) return;  // still queued or running
    if (st->succeeded()) {
      if (std::find(t.done.begin(), t.done.end(), cam) == t.done.end()) t.done.push_back(cam);
    } else {
      failed.push_back(i);
      failures += cam + " (job " + t.job_id + "_" + std::to_string(i) + ", " + st->state + ", exit " +
                  std::to_string(st->exit_code) + ")\n" + logTail(t, t.job_id, i);
    }
  }
  if (failed.empty()) return mapsDone(t, finished);
  std::vector<int> again;
  for (int i : failed)
    if (t.attempts[t.cameras[static_cast<std::size_t>(i)]] <= options_.max_retries) again.push_back(i);
  if (again.size() == failed.size()) {
    spdlog::warn("[{}] slurm: {} task(s) of job {} failed; resubmitting:\n{}", t.take_id, failed.size(), t.job_id,
                 failures);
    {
      std::lock_guard<std::mutex> g(mutex_);
      ++retries_;
    }
    submitTake(t, again);
    finished = t.job_id.empty();
    return;
  }
  fail(t, "job_failed",
       "reconstruction failed on the cluster after " + std::to_string(options_.max_retries + 1) +
           " attempts:\n" + failures);
  finished = true;
}

void SlurmRunner::mapsDone(Take& t, bool& finished) {
  finished = true;
  t.maps_seconds = unixNow() - t.started_unix;
  json outputs, metrics;
  std::string problem;
  if (!readMaps(t.dir, t.cameras, outputs, metrics, problem))
    return fail(t, "job_failed", "job " + t.job_id + " ended but " + problem);
  // Geometry as the local runner decides it: two calibrated cameras in
  // take.json (SESSION_FORMAT.md 1.1). Submitted now rather than with
  // --dependency at the start, since a retried camera is a new array job.
  auto skip = geometry::geometrySkipReason(t.dir);
  if (!skip) return finish(t, {{"error", skip.error().message}, {"reason", skip.error().reason}});
  if (skip.value()) return finish(t, {{"skipped", *skip.value()}});
  t.geometry_phase = true;
  if (auto err = submitGeometry(t)) return finish(t, {{"error", *err}, {"reason", "submit_failed"}});
  finished = t.geometry_job_id.empty();  // only when shutdown cut the submission short
}

std::optional<std::string> SlurmRunner::submitGeometry(Take& t) {
  const fs::path logs = t.dir / "recon-jobs";
  std::error_code ec;
  fs::create_directories(logs, ec);
  // Its standard output is polarig's --json result (the geometry's outputs,
  // metrics and seconds), one file per job beside its log.
  const std::string script = "exec " + shellQuote(options_.polarig_command) + " --json reconstruct " +
                             shellQuote(t.dir.string()) + " --geometry-only --threads " +
                             std::to_string(options_.cpus_per_task) + " >" + shellQuote(logs.string() + "/") +
                             "\"$SLURM_JOB_ID\"_geometry.json";
  std::vector<std::string> argv =
      sbatchArgs(t, "polarig-geometry-" + t.take_id, (logs / "%j_geometry.log").string());
  argv.push_back("--wrap=" + script);
  const double submitted_unix = unixNow();
  CommandResult r = runCommand(argv, std::chrono::seconds(60), &cancel_);
  if (cancel_) {  // shutdown: the next polarigd submits it (qc stays pending)
    t.geometry_job_id.clear();
    recordPending(t);
    return std::nullopt;
  }
  const std::optional<std::string> id = submittedJobId(r);
  if (!id) {
    t.geometry_job_id.clear();
    return "sbatch failed for the geometry job" + std::string(r.timed_out ? " (no answer in 60 s)" : "") + ": " +
           trimmed(r.err + r.out);
  }
  t.geometry_job_id = *id;
  t.geometry_job_ids.push_back(*id);
  t.geometry_submitted_unix = submitted_unix;
  ++t.geometry_attempts;
  {
    std::lock_guard<std::mutex> g(mutex_);
    ++jobs_submitted_;
    ++geometry_jobs_;
  }
  spdlog::info("[{}] slurm: geometry job {} submitted (attempt {})", t.take_id, *id, t.geometry_attempts);
  recordPending(t);
  return std::nullopt;
}

void SlurmRunner::pollGeometry(Take& t, bool& finished) {
  finished = false;
  auto resubmit = [&] {
    if (auto err = submitGeometry(t)) {
      finish(t, {{"error", *err}, {"reason", "submit_failed"}});
      finished = true;
    } else {
      finished = t.geometry_job_id.empty();
    }
  };
  if (t.geometry_job_id.empty()) return resubmit();  // resumed before its submission
  auto states = jobStates(t.geometry_job_id);
  if (cancel_) return;  // shutdown cut the query short: decide nothing
  const std::string job = t.geometry_job_id;
  const fs::path result_file = t.dir / "recon-jobs" / (job + "_geometry.json");
  auto geometryOf = [&]() -> json {
    auto r = readJsonFile(result_file);
    json g = r && r->is_object() ? r->value("geometry", json()) : json();
    return g.is_object() && g.contains("outputs") && g.contains("metrics") ? g : json();
  };
  std::optional<SlurmTaskState> st;
  if (states && states->count(0)) st = states->at(0);
  // Forgotten by the scheduler: the job's result file says whether it made
  // the geometry (polarig writes it only on success).
  if (!st) st = geometryOf().is_null() ? SlurmTaskState{"FAILED", 1} : SlurmTaskState{"COMPLETED", 0};
  if (!st->terminal()) return;  // still queued or running
  if (st->succeeded()) {
    const json g = geometryOf();
    if (g.is_null()) {
      finish(t, {{"error", "geometry job " + job + " ended but its result " + result_file.string() + " is unreadable"},
                 {"reason", "job_failed"}});
    } else {
      spdlog::info("[{}] slurm: geometry job {} done ({:.2f} s)", t.take_id, job, g.value("seconds", 0.0));
      finish(t, {{"outputs", g["outputs"]}, {"metrics", g["metrics"]}, {"seconds", g.value("seconds", json())}});
    }
    finished = true;
    return;
  }
  const std::string tail = lastLines(t.dir / "recon-jobs" / (job + "_geometry.log"), 10);
  if (t.geometry_attempts <= options_.max_retries) {
    spdlog::warn("[{}] slurm: geometry job {} failed ({}, exit {}); resubmitting:\n{}", t.take_id, job, st->state,
                 st->exit_code, tail);
    {
      std::lock_guard<std::mutex> g(mutex_);
      ++retries_;
    }
    return resubmit();
  }
  // For good. The maps stay done, as with the local runner: the event's
  // "geometry" says why.
  const std::string why = geometryFailure(tail, job, *st);
  spdlog::error("[{}] slurm: geometry failed after {} attempt(s): {}", t.take_id, t.geometry_attempts, why);
  {
    std::lock_guard<std::mutex> g(mutex_);
    ++geometry_failed_;
  }
  finish(t, {{"error", why}, {"reason", "job_failed"}, {"job_id", job}, {"state", st->state},
             {"exit_code", st->exit_code}, {"log", tail}});
  finished = true;
}

void SlurmRunner::finish(Take& t, const json& geometry) {
  json outputs, metrics;
  std::string problem;
  if (!readMaps(t.dir, t.cameras, outputs, metrics, problem))
    return fail(t, "job_failed", "job " + t.job_id + " ended but " + problem);
  // "seconds": the maps, from the first submission to the last camera done;
  // the geometry's own is in "geometry".
  const double seconds = t.maps_seconds;
  json qc = qcFromMetrics(metrics, seconds);
  qc["runner"] = "slurm";
  qc["job_ids"] = t.job_ids;
  if (!t.geometry_job_ids.empty()) qc["geometry_job_ids"] = t.geometry_job_ids;
  if (record_qc_) record_qc_(t.take_id, t.dir, qc);
  {
    std::lock_guard<std::mutex> g(mutex_);
    ++completed_;
  }
  spdlog::info("[{}] reconstructed on the cluster in {:.1f} s (jobs {}){}", t.take_id, seconds,
               json(t.job_ids).dump(),
               geometry.contains("outputs") ? ", geometry job " + t.geometry_job_id
               : geometry.contains("skipped") ? ", no geometry: " + geometry.value("skipped", "")
                                              : ", geometry failed: " + geometry.value("error", ""));
  json event = {{"take_id", t.take_id}, {"path", t.dir.string()}, {"outputs", outputs},
                {"metrics", metrics},   {"seconds", seconds},       {"runner", "slurm"},
                {"job_ids", t.job_ids}, {"geometry", geometry}};
  if (!t.geometry_job_ids.empty()) event["geometry_job_ids"] = t.geometry_job_ids;
  publish_("reconstruction.completed", event);
}

void SlurmRunner::fail(Take& t, const std::string& reason, const std::string& message, const json& extra) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    ++failed_;
  }
  spdlog::error("[{}] reconstruction failed ({}): {}", t.take_id, reason, message);
  json qc = {{"state", "failed"}, {"reason", reason}, {"message", message}, {"runner", "slurm"},
             {"job_ids", t.job_ids}, {"attempts", t.attempts}};
  if (record_qc_) record_qc_(t.take_id, t.dir, qc);
  json event = {{"take_id", t.take_id}, {"path", t.dir.string()}, {"reason", reason}, {"message", message},
                {"runner", "slurm"}, {"job_ids", t.job_ids}};
  if (extra.is_object()) event.update(extra);
  publish_("reconstruction.failed", event);
}

void SlurmRunner::run() {
  probeStorage();
  resumeTakes();
  std::vector<Take> following;
  std::unique_lock<std::mutex> lock(mutex_);
  while (!stopping_) {
    // New takes: read their cameras and submit them (or skip them when the
    // storage is not shared).
    while (!incoming_.empty() && !stopping_) {
      Take t = std::move(incoming_.front());
      incoming_.pop_front();
      // Already followed (a restart both resumes a pending take from its qc
      // and is handed it again as awaiting qc; or it was submitted twice):
      // its jobs in flight give the one outcome.
      if (std::any_of(following.begin(), following.end(), [&](const Take& f) {
            std::error_code ec;
            return f.dir == t.dir || fs::equivalent(f.dir, t.dir, ec);
          })) {
        ++duplicates_;
        spdlog::info("[{}] slurm: already following this take's jobs; not submitted again", t.take_id);
        continue;
      }
      const std::optional<std::string> problem = storage_problem_;
      ++following_;
      lock.unlock();
      bool keep = true;
      if (!t.cameras.empty()) {
        // Resumed from take.json: poll it like the others.
      } else if (problem) {
        fail(t, "storage_not_shared", *problem + "; run polarig reconstruct " + t.dir.string() + " on this host");
        keep = false;
      } else if (auto m = readJsonFile(t.dir / "take.json"); !m) {
        fail(t, "no_take", (t.dir / "take.json").string() + " is unreadable");
        keep = false;
      } else {
        const json cameras = m->value("cameras", json::array());
        for (const auto& c : cameras)
          if (c.is_object() && c.contains("id")) t.cameras.push_back(c.at("id").get<std::string>());
        if (t.cameras.empty()) {
          fail(t, "no_cameras", (t.dir / "take.json").string() + " lists no cameras");
          keep = false;
        } else {
          t.started_unix = unixNow();
          std::vector<int> all;
          for (std::size_t i = 0; i < t.cameras.size(); ++i) all.push_back(static_cast<int>(i));
          submitTake(t, all);
          keep = !t.job_id.empty();
        }
      }
      lock.lock();
      if (keep) {
        following.push_back(std::move(t));
      } else {
        --following_;
      }
    }
    lock.unlock();
    for (auto it = following.begin(); it != following.end();) {
      bool finished = false;
      poll(*it, finished);
      if (finished) {
        it = following.erase(it);
        std::lock_guard<std::mutex> g(mutex_);
        --following_;
      } else {
        ++it;
      }
    }
    lock.lock();
    cv_.wait_for(lock, std::chrono::milliseconds(static_cast<long>(options_.poll_interval_s * 1000)),
                 [this] { return stopping_ || !incoming_.empty(); });
  }
}

}  // namespace polarig::daemon
