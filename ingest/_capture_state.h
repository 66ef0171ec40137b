// The state of drivelog.ingest._capture: a session's tick rules (Rules), an episode's rule state and the tick's
// ruled values (Ruled), the observation's inputs (Observing), and an episode's capture (Capture), which holds
// the last tick's gathered state and the buffers reused tick after tick.

#ifndef DRIVELOG_INGEST_CAPTURE_STATE_H
#define DRIVELOG_INGEST_CAPTURE_STATE_H

#ifndef PY_SSIZE_T_CLEAN
#define PY_SSIZE_T_CLEAN
#endif
#include <Python.h>

#include <cmath>
#include <cstddef>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

#include "_capture_api.h"

namespace drivelog::capture {

// The tick rules' inputs (functions in _capture_rules.h).
struct Rules {  // a session's fixed inputs: SessionConfig's limits and the network's lanes and programs
    long stall_ticks = 0, idle_ticks = 0, max_steps = 0;
    double clear_tls_m = 0, clear_leader_m = 0, tick_s = 0;
    std::unordered_map<std::string, long> lane_counts;  // edge id -> its lane count
    std::unordered_map<std::string, std::vector<std::pair<double, std::string>>> programs;  // (duration, state)
    // the reward's weights (shaping.RewardConfig's fields, by name) and red_approach_yellow
    double progress_per_m = 0, time_per_tick = 0, idle_per_tick = 0, jerk = 0, ttc_margin_s = 0, ttc = 0;
    double red_margin_mps2 = 0, red_approach = 0, overspeed = 0, emergency_brake = 0;
    double success = 0, collision = 0, red_light = 0, stalled = 0;
    bool red_approach_yellow = false;
    // a controlled ego's action set (tickrules.drive_accel) and the controllers' limits (shaping's constants, by
    // name in tickrules.RULE_CONSTANTS)
    struct Action {
        double accel, target;  // target NaN: no target speed
        bool follows_leader, gentle;  // gentle: the gentle set's controller (shaping.speed_control)
        long lane_change, skill;  // skill 0 none, 1 line, 2 follow
        double brake;  // the hardest braking the action asks for (m/s², > 0)
    };
    std::vector<Action> actions;
    double max_accel = 0, max_brake = 0, speed_gain = 0, gentle_gain = 0, gentle_settle = 0;
    double idm_gap = 0, idm_headway = 0, idm_comfort = 0;
    // the metrics' and the observation's constants (tickrules.RULE_CONSTANTS: each the Python constant's value)
    double emergency_brake_mps2 = 0, leader_lookahead_m = 0, foe_time_cap_s = 0, tls_eta_cap_s = 0;
    double stop_decel_cap = 0, ttc_cap_s = 0;
};

constexpr int kTerms = 9;  // shaping.REWARD_TERMS

// Outcome codes, as drivelog.ingest.sim.tickrules.OUTCOMES orders them.
enum Outcome { kNone = 0, kCollision, kRedLight, kSuccess, kStalled, kTimeout };

// One episode's rule state and the tick's results (kept in the Capture, which is made per episode).
struct Ruled {
    // state across ticks (the session's EpisodeState simulation-side fields)
    long stopped = 0, idle = 0;
    double last_speed = 0, last_remaining = INFINITY, last_limit = 0, last_gap = INFINITY, last_leader_speed = 0;
    double last_tls_m = INFINITY;
    bool has_prev_tls = false;
    NextTLS prev_tls{};
    std::string prev_lane;
    // this tick
    char tls_char = 0;  // 0: no light ahead
    double tls_dist = INFINITY, signal_change = INFINITY, remaining = 0, speed = 0;
    long lane_count = 1;
    bool red = false, idle_free = false;
    int outcome = kNone;
    // the ego record's values (tick_records.Record): the last ego tick's, and the state they follow from
    bool has_last_ego = false;
    double prev_accel = 0, prev_distance = 0;
    struct {
        double accel, jerk, progress, ttc, speed, limit, tls_dist, distance;
        char tls_char;
    } last_ego{};
    bool brake = false, has_terms = false;
    double ttc_after = 0, reward = 0, terms[kTerms] = {};
};

struct TurnNet;  // the minor turn's caches (_capture_turn.h)

// What the observation needs beyond the tick's state (attach_observe()): the network's bounds, the episode's
// route length, the minor turn's caches.
struct Observing {
    TurnNet* turn = nullptr;
    PyObject* turn_owner = nullptr;  // the TurnNet capsule, kept alive while this capture uses it
    double xmin = 0, ymin = 0, xmax = 0, ymax = 0, route_total = 1;
};

constexpr int kRows = 7;  // x y z speed accel angle distance

// One episode's fixed inputs and the buffers reused tick after tick.
struct Capture {
    std::string ego_id, to_edge;
    double to_pos = 0, leader_lookahead = 0, foe_lookahead = 0;
    bool has_radius = false;
    float radius = 0;
    size_t nearest = 0;
    double near_scale = 1, speed_scale = 1;
    std::vector<std::string> tls_ids;
    std::vector<PyObject*> tls_state_objs;  // last tick's state strings, reused while unchanged
    std::vector<std::string> tls_state_strs;
    std::vector<std::string> id_keys;  // the last tick's kept actor ids and their Python strings (ids_list)
    std::vector<PyObject*> id_objs;
    // per tick
    std::vector<std::string> ids;
    std::vector<double> x, y, z, speed, accel, angle;
    std::vector<float> block;     // kRows x m, row-major
    std::vector<size_t> kept;     // index into ids of each actor column
    std::vector<size_t> near;     // column indices, nearest first
    std::vector<double> features;  // 3 per nearest actor, padded to 3 * nearest
    bool has_ego = false;
    double ego_state[6] = {0, 0, 0, 0, 0, 0};
    bool has_leader = false;
    std::string leader_id;
    double leader_gap = 0, leader_speed = 0;
    bool has_tls = false;
    NextTLS tls{};
    double next_switch = 0, now = 0;
    int phase = 0;
    bool has_foe = false;
    double foe_ego_dist = 0, foe_time = 0, foe_ego_exit = 0, foe_clear = 0;
    bool foe_yield = false;
    std::string lane, road;
    int lane_index = 0;
    double driving_distance = 0, distance = 0, allowed_speed = 0;
    std::vector<std::string> tls_states;
    std::vector<CollisionData> hits;
    bool arrived = false, teleporting = false;
    // the tick rules (advance/collect), once attach_rules() gave them
    const Rules* rules = nullptr;
    PyObject* rules_owner = nullptr;  // the Rules capsule, kept alive while this capture uses it
    Ruled ruled;
    // the observation (advance/collect with observe), once attach_observe() gave its inputs
    Observing observing;
    bool has_obs = false;
    std::vector<double> obs;
    double turn[3] = {1, 0, 1};

    ~Capture() {
        for (PyObject* o : tls_state_objs) Py_XDECREF(o);
        for (PyObject* o : id_objs) Py_DECREF(o);
        Py_XDECREF(rules_owner);
        Py_XDECREF(observing.turn_owner);
    }
};

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_STATE_H
