// needlefuse_client - a 1 kHz control loop talking to `needlefuse stream` over UDP (protocol 1).
//
//   needlefuse_client --trial TRIAL.txt [--server 127.0.0.1:9870] [--listen 127.0.0.1:9871]
//                     [--rate-hz 1000] [--out estimates.csv]
//
// TRIAL.txt holds a recorded insertion, one event per line in the order a live loop sees them:
//   ft <time_s> <depth_m> <Fx> <Fy> <Fz> <Mx> <My> <Mz>     (nan: a dropped value, sent as null)
//   us <time_s> <z_m> <deflection_m> <sigma_m>              (sent as soon as it is reached)
// Each ft line waits for its tick of the loop; the us lines after it go at once.
//
// It first sends a hello and checks the server's protocol, then streams the trial, every message
// with a seq (its line number), and receives the replies on a second thread.  At the end it
// prints how many estimates came back, the round-trip latency (send to reply received) p50/p99,
// and writes the estimates, 17 significant digits, to --out.  Exit 0 when every ft message got
// its estimate, 1 when some did not, 2 on a usage or socket error.
//
// POSIX sockets, C++17, no dependencies besides nf_json.hpp (beside this file).

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "nf_json.hpp"

namespace {

constexpr int kProtocol = 1;

struct Event {
    bool ft = true;
    double v[8] = {0};  // ft: t, depth, 6 wrench; us: t, z, deflection, sigma
};

struct Reply {
    bool seen = false;
    bool estimate = false;
    int64_t recv_ns = 0;
    double time_s = 0, depth_m = 0, tip_m = 0, tip_sigma_m = 0, tip_x_m = 0, tip_x_sigma_m = 0;
    bool skipped = false;
    std::string type, message;
};

int64_t now_ns() {
    timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return int64_t(ts.tv_sec) * 1000000000 + ts.tv_nsec;
}

void sleep_until_ns(int64_t t) {
    timespec ts{static_cast<time_t>(t / 1000000000), static_cast<long>(t % 1000000000)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) != 0) {
    }
}

bool parse_address(const std::string& spec, sockaddr_in& out) {
    auto colon = spec.rfind(':');
    if (colon == std::string::npos) return false;
    std::memset(&out, 0, sizeof out);
    out.sin_family = AF_INET;
    int port = std::atoi(spec.c_str() + colon + 1);
    if (port <= 0 || port > 65535) return false;
    out.sin_port = htons(static_cast<uint16_t>(port));
    return inet_pton(AF_INET, spec.substr(0, colon).c_str(), &out.sin_addr) == 1;
}

double read_double(const std::string& s) {
    if (s == "nan" || s == "NaN") return std::nan("");
    return std::strtod(s.c_str(), nullptr);
}

bool read_trial(const std::string& path, std::vector<Event>& events) {
    std::ifstream in(path);
    if (!in) return false;
    std::string line;
    while (std::getline(in, line)) {
        std::istringstream ss(line);
        std::string kind, tok;
        if (!(ss >> kind)) continue;
        Event e;
        e.ft = kind == "ft";
        int n = e.ft ? 8 : 4;
        for (int i = 0; i < n; ++i) {
            if (!(ss >> tok)) return false;
            e.v[i] = read_double(tok);
        }
        events.push_back(e);
    }
    return true;
}

std::string message_of(const Event& e, long long seq) {
    nf::Writer w;
    if (e.ft) {
        w.str("type", "ft").integer("seq", seq).num("time_s", e.v[0]).num("depth_m", e.v[1]);
        w.nums("wrench", e.v + 2, 6);
    } else {
        w.str("type", "us").integer("seq", seq).num("time_s", e.v[0]).num("z_m", e.v[1]);
        w.num("deflection_m", e.v[2]);
        if (std::isfinite(e.v[3])) w.num("sigma_m", e.v[3]);
    }
    return w.done();
}

double percentile(std::vector<double> v, double q) {
    if (v.empty()) return std::nan("");
    std::sort(v.begin(), v.end());
    // the order statistic ceil(q n), as numpy's "inverted_cdf"
    size_t rank = static_cast<size_t>(std::ceil(q / 100.0 * static_cast<double>(v.size())));
    rank = std::min(std::max<size_t>(rank, 1), v.size());
    return v[rank - 1];
}

}  // namespace

int main(int argc, char** argv) {
    std::string server = "127.0.0.1:9870", listen = "127.0.0.1:9871", trial, out_path = "estimates.csv";
    double rate_hz = 1000.0;
    for (int i = 1; i < argc; ++i) {
        std::string a = argv[i];
        auto next = [&]() -> std::string {
            if (i + 1 >= argc) {
                std::fprintf(stderr, "needlefuse_client: %s needs a value\n", a.c_str());
                std::exit(2);
            }
            return argv[++i];
        };
        if (a == "--server") server = next();
        else if (a == "--listen") listen = next();
        else if (a == "--trial") trial = next();
        else if (a == "--out") out_path = next();
        else if (a == "--rate-hz") rate_hz = std::atof(next().c_str());
        else {
            std::fprintf(stderr, "needlefuse_client: unknown option %s\n", a.c_str());
            return 2;
        }
    }
    std::vector<Event> events;
    if (trial.empty() || !read_trial(trial, events) || !(rate_hz > 0)) {
        std::fprintf(stderr, "needlefuse_client: --trial FILE (ft/us lines) is needed and must be readable\n");
        return 2;
    }
    sockaddr_in to{}, me{};
    if (!parse_address(server, to) || !parse_address(listen, me)) {
        std::fprintf(stderr, "needlefuse_client: addresses are HOST:PORT (IPv4)\n");
        return 2;
    }
    int tx = socket(AF_INET, SOCK_DGRAM, 0);
    int rx = socket(AF_INET, SOCK_DGRAM, 0);
    int big = 4 << 20;
    setsockopt(rx, SOL_SOCKET, SO_RCVBUF, &big, sizeof big);
    timeval tv{0, 200000};  // the receiver wakes up every 0.2 s to see whether it is done
    setsockopt(rx, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    if (tx < 0 || rx < 0 || bind(rx, reinterpret_cast<sockaddr*>(&me), sizeof me) != 0) {
        std::perror("needlefuse_client: socket");
        return 2;
    }
    auto send = [&](const std::string& m) {
        sendto(tx, m.data(), m.size(), 0, reinterpret_cast<sockaddr*>(&to), sizeof to);
    };

    // seq 0 is the hello; seq k (1..n) the k-th event
    const size_t n = events.size();
    std::vector<Reply> replies(n + 1);
    std::vector<int64_t> sent_ns(n + 1, 0);
    std::atomic<bool> done{false};
    std::atomic<long> n_replies{0};
    nf::Flat hello;
    std::thread receiver([&] {
        char buf[65536];
        while (!done.load()) {
            ssize_t len = recv(rx, buf, sizeof buf, 0);
            if (len < 0) continue;  // the timeout: look at `done`
            int64_t t = now_ns();
            nf::Flat m;
            std::string err;
            if (!nf::Reader(buf, static_cast<size_t>(len)).object(m, err)) {
                std::fprintf(stderr, "needlefuse_client: a reply that is not JSON (%s)\n", err.c_str());
                continue;
            }
            double seq = nf::number(m, "seq");
            if (!(seq >= 0 && seq <= static_cast<double>(n))) continue;  // not ours
            Reply& r = replies[static_cast<size_t>(seq)];
            if (r.seen) continue;  // a second answer (the hello is sent until one comes back)
            if (seq == 0) hello = m;  // read by the main thread after n_replies counts it
            r.type = nf::text(m, "type");
            r.estimate = r.type == "estimate";
            r.message = nf::text(m, "message");
            r.time_s = nf::number(m, "time_s");
            r.depth_m = nf::number(m, "depth_m");
            r.tip_m = nf::number(m, "tip_m");
            r.tip_sigma_m = nf::number(m, "tip_sigma_m");
            r.tip_x_m = nf::number(m, "tip_x_m");
            r.tip_x_sigma_m = nf::number(m, "tip_x_sigma_m");
            auto sk = m.find("skipped");
            r.skipped = sk != m.end() && sk->second.kind == nf::Value::Bool && sk->second.boolean;
            r.recv_ns = t;
            r.seen = true;  // written last; read by the main thread only after the join
            n_replies.fetch_add(1);
        }
    });

    // hello: ask until the server answers (it may still be starting)
    std::string hello_msg = nf::Writer().str("type", "hello").integer("protocol", kProtocol)
                                .integer("seq", 0).done();
    int64_t give_up = now_ns() + 10'000'000'000LL;
    int hellos = 0;
    while (n_replies.load() == 0 && now_ns() < give_up) {
        send(hello_msg);
        ++hellos;
        for (int k = 0; k < 250 && n_replies.load() == 0; ++k) usleep(2000);  // 0.5 s
    }
    if (n_replies.load() == 0) {
        done = true;
        receiver.join();
        std::fprintf(stderr, "needlefuse_client: no answer to hello from %s\n", server.c_str());
        return 2;
    }
    int protocol = static_cast<int>(nf::number(hello, "protocol"));
    std::printf("server: protocol %d, needlefuse %s, variant %s, planes %g, needle L = %.17g m, EI = %.17g N m^2"
                " (hellos sent %d)\n",
                protocol, nf::text(hello, "needlefuse").c_str(), nf::text(hello, "variant").c_str(),
                nf::number(hello, "planes"), nf::number(hello, "needle.length_m"),
                nf::number(hello, "needle.flexural_rigidity_nm2"), hellos);
    if (protocol != kProtocol) {
        std::fprintf(stderr, "needlefuse_client: the server speaks protocol %d, this client %d\n", protocol,
                     kProtocol);
    }

    // the loop: ft messages on the ticks of a steady clock, detections as soon as reached
    const int64_t period = static_cast<int64_t>(std::llround(1e9 / rate_hz));
    const int64_t t0 = now_ns() + 20'000'000;
    std::vector<double> late_us;
    int64_t tick = 0;
    size_t n_ft = 0;
    for (size_t k = 0; k < n; ++k) {
        const Event& e = events[k];
        std::string m = message_of(e, static_cast<long long>(k + 1));
        if (e.ft) {
            int64_t target = t0 + tick * period;
            sleep_until_ns(target);
            late_us.push_back(static_cast<double>(now_ns() - target) / 1e3);
            ++tick;
            ++n_ft;
        }
        sent_ns[k + 1] = now_ns();
        send(m);
    }
    // the last replies: up to 5 s (a loaded machine may hold the server back)
    int64_t end = now_ns() + 5'000'000'000LL;
    while (n_replies.load() < static_cast<long>(n + 1) && now_ns() < end) usleep(1000);
    done = true;
    receiver.join();

    size_t back = 0, errors = 0;
    std::vector<double> rtt_us;
    std::FILE* out = std::fopen(out_path.c_str(), "w");
    if (!out) {
        std::perror(out_path.c_str());
        return 2;
    }
    std::fprintf(out, "seq,time_s,depth_m,tip_m,tip_sigma_m,tip_x_m,tip_x_sigma_m,skipped\n");
    for (size_t k = 1; k <= n; ++k) {
        const Reply& r = replies[k];
        if (!r.seen) continue;
        if (r.type == "error") {
            ++errors;
            std::fprintf(stderr, "needlefuse_client: seq %zu: %s\n", k, r.message.c_str());
        }
        if (!events[k - 1].ft || !r.estimate) continue;
        ++back;
        rtt_us.push_back(static_cast<double>(r.recv_ns - sent_ns[k]) / 1e3);
        std::fprintf(out, "%zu,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%d\n", k, r.time_s, r.depth_m, r.tip_m,
                     r.tip_sigma_m, r.tip_x_m, r.tip_x_sigma_m, r.skipped ? 1 : 0);
    }
    std::fclose(out);
    std::printf("ft sent %zu, estimates back %zu, error replies %zu\n", n_ft, back, errors);
    std::printf("round trip p50 %.1f us, p99 %.1f us, max %.1f us; send late p99 %.1f us\n",
                percentile(rtt_us, 50), percentile(rtt_us, 99), percentile(rtt_us, 100),
                percentile(late_us, 99));
    close(tx);
    close(rx);
    return back == n_ft ? 0 : 1;
}
