// The tick rules of drivelog.ingest._capture: what the session's raw tick says, from the gathered state.
//
// drivelog.ingest.sim.tickrules.PythonRules.apply, comparison for comparison, so both paths give the same raw
// tick bit for bit (tests/test_tickrules.py runs both on every tick of whole episodes): the leader, the next
// light's state, distance and countdown over its fixed program, the lane and its edge's lane count, the route
// left, a red-light crossing, the stopped and idle counters, and the outcome. Python's min()/max() return
// their first argument unless the second compares greater/less, NaN included, and are written out as such.
// Its state (Rules, Ruled) is in _capture_state.h; the Python functions that make and apply it in _capture.cpp.

#ifndef DRIVELOG_INGEST_CAPTURE_RULES_H
#define DRIVELOG_INGEST_CAPTURE_RULES_H

#include <cctype>
#include <cmath>
#include <string>

#include "_capture_api.h"
#include "_capture_gather.h"
#include "_capture_state.h"
#include "_capture_turn.h"

namespace drivelog::capture {

inline double min_py(double a, double b) { return b < a ? b : a; }  // Python's min(a, b)
inline double max_py(double a, double b) { return b > a ? b : a; }  // Python's max(a, b)

inline double signal_change_s(const Rules& r, const std::string& tls, long link, char state, double phase_left,
                       long phase) {
    double left = 0.0 > phase_left ? 0.0 : phase_left;
    auto found = r.programs.find(tls);
    if (found == r.programs.end() || found->second.empty()) return left;
    const auto& phases = found->second;
    const long n = static_cast<long>(phases.size());
    const char colour = static_cast<char>(std::tolower(static_cast<unsigned char>(state)));
    long j = phase;
    for (long k = 0; k < n; ++k) {
        j = ((j + 1) % n + n) % n;  // Python's modulo
        const std::string& states = phases[j].second;
        if (left >= 60.0 || link < 0 || link >= static_cast<long>(states.size())
            || std::tolower(static_cast<unsigned char>(states[link])) != colour)
            break;
        left += phases[j].first;
    }
    return 60.0 < left ? 60.0 : left;
}

inline bool red_char(char c) { return c == 'r' || c == 'R'; }

// Session's crossing rule: entering a junction (normal lane -> internal lane) through a link whose light was
// red on the tick before and is red now.
inline bool crossed_red(Capture& c, Ruled& e) {
    const bool had = e.has_prev_tls;
    const NextTLS prev = e.prev_tls;
    const std::string prev_lane = e.prev_lane;
    e.has_prev_tls = c.has_tls;
    if (c.has_tls) e.prev_tls = c.tls;
    e.prev_lane = c.lane;
    const bool internal = !c.lane.empty() && c.lane[0] == ':';
    if (!had || (!prev_lane.empty() && prev_lane[0] == ':') || !internal || prev.dist > 20.0) return false;
    std::string state;
    size_t i = 0;
    while (i < c.tls_states.size() && c.tls_ids[i] != prev.id) ++i;  // a lean tick read no light's state
    state = i < c.tls_states.size() ? c.tls_states[i] : g_api.tls_state(prev.id);
    return red_char(prev.state) && prev.tlIndex >= 0 && prev.tlIndex < static_cast<int>(state.size())
        && red_char(state[prev.tlIndex]);
}

inline int outcome_of(const Rules& r, const Capture& c, const Ruled& e, bool reached, long step) {
    if (!c.hits.empty()) return kCollision;
    if (e.red) return kRedLight;
    if (reached) return kSuccess;
    if (!c.has_ego || e.stopped >= r.stall_ticks || e.idle >= r.idle_ticks || c.teleporting) return kStalled;
    if (step >= r.max_steps - 1) return kTimeout;
    return kNone;
}

// shaping.red_ahead_m: the next light's distance where red_approach applies, else inf.
inline double red_ahead(const Rules& r, char state, double tls_m, double speed, double signal_change) {
    if (state == 'r' || state == 'R') return tls_m;
    if (r.red_approach_yellow && (state == 'y' || state == 'Y') && speed * signal_change < tls_m) return tls_m;
    return INFINITY;
}

// metrics.ttc_s: the time to collision with a leader ``gap`` ahead; inf when not closing or beyond the lookahead.
inline double ttc_s(const Rules& r, double gap, double speed, double leader_speed) {
    const double closing = speed - leader_speed;
    return (!(gap <= r.leader_lookahead_m) || closing <= 0.0) ? INFINITY : max_py(gap, 0.0) / closing;
}

// shaping.RewardConfig.term_values, term for term.
inline void reward_terms(const Rules& r, Ruled& e, double progress_m, double jerk, double ttc, double speed, double limit,
                  bool brake, double red_m) {
    const double need = std::isfinite(red_m) ? speed * speed / (2.0 * max_py(red_m, 0.5)) : 0.0;
    const double over = min_py(max_py(need - r.red_margin_mps2, 0.0), 5.0);
    const int o = e.outcome;
    const double terminal = o == kSuccess ? r.success : o == kCollision ? r.collision : o == kRedLight ? r.red_light
        : o == kStalled ? r.stalled : 0.0;
    const double t[kTerms] = {
        r.progress_per_m * progress_m, r.time_per_tick, e.idle_free ? r.idle_per_tick : 0.0, r.jerk * std::fabs(jerk),
        ttc < r.ttc_margin_s ? r.ttc * (r.ttc_margin_s - ttc) : 0.0, over > 0 ? r.red_approach * over : 0.0,
        speed > limit && limit > 0 ? r.overspeed * (speed - limit) : 0.0, brake ? r.emergency_brake : 0.0, terminal,
    };
    e.reward = 0.0;
    for (int k = 0; k < kTerms; ++k) {  // in order from 0.0, as Python's sum() of floats (up to 3.11)
        e.terms[k] = t[k];
        e.reward += t[k];
    }
}

// tickrules.PythonRules._record: the ego record's values of the tick (without an ego, its last tick's).
inline void record_tick(const Rules& r, const Capture& c, Ruled& e, long step, double limit, double gap, double lspeed) {
    auto& l = e.last_ego;
    const bool had_ego = e.has_last_ego;  // an earlier tick's record, so prev_accel is its acceleration
    if (c.has_ego) {
        const double accel = c.ego_state[4], speed = e.speed, rem = e.remaining;
        l.accel = accel;
        l.jerk = had_ego ? (accel - e.prev_accel) / r.tick_s : 0.0;  // metrics.jerk_mps3
        l.progress = std::isfinite(rem) ? min_py(1.0, max_py(0.0, 1.0 - rem / c.observing.route_total)) : 0.0;
        l.ttc = ttc_s(r, gap, speed, lspeed);
        l.speed = speed, l.limit = limit, l.tls_char = e.tls_char, l.tls_dist = e.tls_dist, l.distance = c.distance;
        e.has_last_ego = true;
    }
    if (!e.has_last_ego) return;
    const bool hit = !c.hits.empty();
    const double prev = c.has_ego ? (had_ego ? e.prev_accel : 0.0) : l.accel;
    e.brake = l.accel < r.emergency_brake_mps2 && r.emergency_brake_mps2 <= prev;  // metrics.emergency_brake_edge
    e.ttc_after = hit ? 0.0 : l.ttc;
    e.has_terms = step != 0 || e.outcome != kNone;
    e.reward = 0.0;
    if (e.has_terms) {
        const double d = l.distance - e.prev_distance;
        reward_terms(r, e, step != 0 && c.has_ego ? max_py(0.0, d) : 0.0, l.jerk, e.ttc_after, l.speed, l.limit,
                     e.brake, red_ahead(r, l.tls_char, l.tls_dist, l.speed, e.signal_change));
    }
    e.prev_accel = l.accel, e.prev_distance = l.distance;
}

// ------------------------------------------------------------------------------------------ the ego's action
// drivelog.ingest.sim.tickrules.drive_accel and shaping's controllers (idm_accel, skill_accel, speed_control),
// operation for operation: Python's x ** n on floats is libm's pow(), its min()/max() are min_py()/max_py().

inline double clamp_accel(const Rules& r, double a) { return min_py(max_py(a, -r.max_brake), r.max_accel); }

inline double idm(const Rules& r, double speed, double limit, double gap, double obstacle) {
    const double v0 = max_py(limit, 0.1);
    const double free = 1.0 - std::pow(speed / v0, 4.0);
    if (!std::isfinite(gap)) return clamp_accel(r, r.max_accel * free);
    const double dv = speed - obstacle;
    const double wanted = r.idm_gap
        + max_py(0.0, speed * r.idm_headway + speed * dv / (2.0 * std::sqrt(r.max_accel * r.idm_comfort)));
    return clamp_accel(r, r.max_accel * (free - std::pow(wanted / max_py(gap, 0.1), 2.0)));
}

inline double speed_control(const Rules& r, double target, double speed, bool gentle) {
    const double error = target - speed, dt = r.tick_s;
    if (gentle) {
        double accel = r.gentle_gain * error;
        if (std::fabs(accel) < r.gentle_settle)
            accel = std::copysign(min_py(r.gentle_settle, std::fabs(error) / dt), error);
        return clamp_accel(r, accel);
    }
    if (std::fabs(error) <= r.max_accel * dt) return error > 0 ? error / dt : max_py(error / dt, -r.max_brake);
    return clamp_accel(r, r.speed_gain * error);
}

// The action's acceleration from the last tick's values (the ruled tick's drive).
inline double drive_accel(const Rules& r, const Rules::Action& a, const Ruled& e) {
    const double speed = e.last_speed, limit = e.last_limit, gap = e.last_gap, lspeed = e.last_leader_speed;
    double accel;
    if (a.skill != 0) {
        accel = idm(r, speed, limit, gap, lspeed);
        if (a.skill == 1 && std::isfinite(e.last_tls_m))
            accel = min_py(accel, idm(r, speed, limit, max_py(e.last_tls_m - 1.0, 0.1), 0.0));
    } else if (std::isnan(a.target)) {
        accel = a.accel;
    } else {
        accel = speed_control(r, a.target * limit, speed, a.gentle);
        if (a.follows_leader && std::isfinite(gap)) accel = min_py(accel, idm(r, speed, limit, gap, lspeed));
    }
    return max_py(accel, -a.brake);
}

// tickrules.change_lane from the last tick's lane (the ego has not moved since).
inline void change_lane(const Rules& r, const Capture& c, long delta) {
    auto lanes = r.lane_counts.find(c.road);
    const long target = c.lane_index + delta;
    if (lanes != r.lane_counts.end() && !(!c.lane.empty() && c.lane[0] == ':') && 0 <= target
        && target < lanes->second)
        g_api.change_lane(c.ego_id, static_cast<int>(target), 1.0);
}

// arrived: -1 as SUMO reports it, 0/1 as given (the episode's first tick says 0).
inline void apply_rules(const Rules& r, Capture& c, Ruled& e, long step, int arrived_flag) {
    const bool arrived = arrived_flag < 0 ? c.arrived : arrived_flag != 0;
    double limit = 0.0, leader_gap = INFINITY, leader_speed = 0.0;
    e.tls_char = 0, e.tls_dist = INFINITY, e.signal_change = INFINITY, e.lane_count = 1, e.red = false;
    if (!c.has_ego) {
        e.speed = e.last_speed;
        e.remaining = arrived ? 0.0 : e.last_remaining;
    } else {
        if (c.has_leader) leader_gap = c.leader_gap, leader_speed = c.leader_speed;
        if (c.has_tls) {
            e.tls_char = c.tls.state, e.tls_dist = c.tls.dist;
            e.signal_change = signal_change_s(r, c.tls.id, c.tls.tlIndex, c.tls.state, c.next_switch - c.now,
                                              c.phase);
        }
        auto lanes = r.lane_counts.find(c.road);
        e.lane_count = lanes != r.lane_counts.end() ? lanes->second : 1;
        e.remaining = c.driving_distance >= 0 ? c.driving_distance : INFINITY;
        limit = c.allowed_speed, e.speed = c.ego_state[3];
        e.red = crossed_red(c, e);
    }
    const bool stopped = e.speed < 0.1;
    const char t = e.tls_char;
    const bool waiting = ((t == 'r' || t == 'R' || t == 'y' || t == 'Y') && e.tls_dist < r.clear_tls_m)
        || leader_gap < r.clear_leader_m;
    e.idle_free = stopped && !waiting && c.has_ego;
    e.stopped = stopped ? e.stopped + 1 : 0;
    e.idle = !stopped ? 0 : e.idle + (e.idle_free ? 1 : 0);
    e.last_speed = e.speed, e.last_remaining = e.remaining;
    if (limit > 0) e.last_limit = limit;
    e.last_gap = leader_gap, e.last_leader_speed = leader_speed, e.last_tls_m = e.tls_dist;
    const double reach = 2 * e.speed * r.tick_s;
    e.outcome = outcome_of(r, c, e, arrived || e.remaining <= (reach > 3.0 ? reach : 3.0), step);
    record_tick(r, c, e, step, limit, leader_gap, leader_speed);
}

// ------------------------------------------------------------------------------------------ the observation
// drivelog.ingest.sim.shaping.observe of the tick's ego record, term for term and in its order (the ego record's
// values as Session.assemble sets them: TTC as drivelog.store.metrics.ttc_s, route progress over the episode's
// route length); tests/test_capture.py compares whole recordings with the Python path byte for byte.

inline double foe_time(const Rules& r, double t) { return min_py(t, r.foe_time_cap_s) / r.foe_time_cap_s; }  // shaping._foe_time

inline void observe_tick(Capture& c) {
    const Rules& r = *c.rules;
    const Ruled& e = c.ruled;
    const Observing& o = c.observing;
    c.turn[0] = 1.0, c.turn[1] = 0.0, c.turn[2] = 1.0;  // turnfoe.NO_TURN
    if (o.turn != nullptr) observe_turn(*o.turn, c.ego_id, c.lane, c.turn);
    const double speed = c.ego_state[3], rem = e.remaining;
    const double gap = c.has_leader ? c.leader_gap : INFINITY, lspeed = c.has_leader ? c.leader_speed : 0.0;
    const bool leader = gap <= r.leader_lookahead_m;
    const double ttc = ttc_s(r, gap, speed, lspeed);
    const char tls = c.has_tls ? static_cast<char>(std::tolower(static_cast<unsigned char>(c.tls.state))) : 0;
    const double d = e.tls_dist, head = c.ego_state[5] * (M_PI / 180.0);
    const double foe_dist = c.has_foe ? c.foe_ego_dist : INFINITY, foe_t = c.has_foe ? c.foe_time : INFINITY;
    const double foe_exit = c.has_foe ? c.foe_ego_exit : INFINITY, foe_clear = c.has_foe ? c.foe_clear : INFINITY;
    double eta = 1.0, need = 0.0;  // shaping.signal_reach
    if (std::isfinite(d)) {
        const double dd = max_py(d, 0.0);
        eta = min_py(speed > 0.01 ? dd / speed : INFINITY, r.tls_eta_cap_s) / r.tls_eta_cap_s;
        need = min_py(speed * speed / (2.0 * max_py(dd, 0.5)), r.stop_decel_cap) / r.stop_decel_cap;
    }
    const double v = max_py(speed, 0.5);  // shaping._foe_window
    c.obs.assign({
        speed / 20.0, c.ego_state[4] / 5.0, c.allowed_speed / 20.0,
        std::isfinite(rem) ? min_py(1.0, max_py(0.0, 1.0 - rem / o.route_total)) : 0.0,
        min_py(rem, 1000.0) / 1000.0, c.lane_index / 3.0,
        double(c.lane_index + 1 < e.lane_count), double(c.lane_index > 0),
        double(leader), leader ? gap / r.leader_lookahead_m : 1.0, leader ? (speed - lspeed) / 20.0 : 0.0,
        leader ? min_py(ttc, r.ttc_cap_s) / r.ttc_cap_s : 1.0,
        min_py(d, 200.0) / 200.0, double(tls == 'r'), double(tls == 'y'), double(tls == 'g'), double(tls == 0),
        2.0 * (c.ego_state[0] - o.xmin) / max_py(o.xmax - o.xmin, 1.0) - 1.0,
        2.0 * (c.ego_state[1] - o.ymin) / max_py(o.ymax - o.ymin, 1.0) - 1.0,
        std::sin(head), std::cos(head),
        min_py(e.signal_change, r.tls_eta_cap_s) / r.tls_eta_cap_s, double(c.has_foe && c.foe_yield), min_py(foe_dist, 60.0) / 60.0,
        foe_time(r, foe_t), eta, need,
        max_py(foe_time(r, foe_clear), -1.0), max_py(foe_time(r, foe_dist / v), -1.0), max_py(foe_time(r, foe_exit / v), -1.0),
        c.turn[0], c.turn[1], c.turn[2],
    });
    c.obs.insert(c.obs.end(), c.features.begin(), c.features.end());
}


// The tick's state and rules; with the observation when asked for (observe) or on the episode's last tick.
// ``lean`` (and not observed): the rules' inputs only (gather); a lean tick that ends the episode is read again
// whole after the rules (SUMO has not stepped: the same state), so the episode's last tick is always whole.
inline void ruled_tick(Capture& c, long step, int arrived_flag, bool observe, bool lean = false) {
    const bool whole = !lean || observe;
    gather(c, whole);
    apply_rules(*c.rules, c, c.ruled, step, arrived_flag);
    if (!whole && c.ruled.outcome != kNone) gather(c);
    c.has_obs = c.has_ego && (observe || c.ruled.outcome != kNone) && c.observing.turn != nullptr;
    if (c.has_obs) observe_tick(c);
}

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_RULES_H
