// drivelog.ingest._capture: one tick of SUMO state in one call, gathered in C++ with the GIL released.
//
// Per tick the session needs every vehicle's position, speed, acceleration and angle, and a dozen values about
// the ego (leader within the lookahead, next signal, junction foes, lane, route), all traffic-light states,
// collisions, arrivals and teleports. Through libsumo's SWIG wrapper that is ~200 Python calls and tuples per
// tick (a quarter of a DriveEnv step, measured); here it is one call that writes float32 columns and returns a
// few small objects.
//
// Like _sumostep, we do not link against libsumo: bind() looks the already-loaded _libsumo extension up with
// dlopen(RTLD_NOLOAD) and takes the addresses of the libsumo C++ getters we call (static member functions, so
// plain function pointers). The structs libsumo returns by value are mirrored below member for member (the
// build needs no SUMO headers); the mangled names pin the C++11 std::string ABI libsumo's wheels use, and any
// symbol that is missing makes bind() return False, so drivelog falls back to the pure-Python capture
// (drivelog.ingest.capture), which produces the same values bit for bit.
//
// Values are exactly what the Python path computes: every getter's double is kept as a double until the one
// rounding to float32 the recorded columns have; the ego-distance column is hypot() of double differences
// rounded to float32 (as numpy's float64 hypot stored into a float32 array), the radius filter compares in
// float32 (numpy 2 casts the Python float to the array's dtype), the nearest actors are ordered by
// (float32 distance, index) as the Python selection's sort is, and the junction foe's time is
// foeDist / max(speed, 0.5) in double with Python's max() on NaN. The observation's nearest-actor features
// (drivelog.ingest.shaping.near_features) are float32 offsets (float32 column minus the ego's coordinate
// rounded to float32, as numpy 2 computes array - Python float) rotated in double with libm's sin and cos of
// angle * (pi / 180) (math.radians); the build keeps sin and cos separate calls (-fno-builtin-sin/cos: no
// sincos fusion) and multiply-adds unfused (-ffp-contract=off), so each value is the Python expression's.
//
// Callers must not call libsumo from another thread while tick() runs (drivelog calls libsumo only from the
// thread that owns the session).

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <exception>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

#include "_nogil.h"

namespace {

// Mirrors of the libsumo structs returned by value (libsumo/TraCIDefs.h, SUMO 1.28).
struct Position {  // libsumo::TraCIPosition: TraCIResult's vtable pointer, then x, y, z
    void* vtable;
    double x, y, z;
    ~Position() {}  // non-trivial, as the original, so it is returned through memory the caller owns
};

struct NextTLS {  // libsumo::TraCINextTLSData
    std::string id;
    int tlIndex;
    double dist;
    char state;
};

struct CollisionData {  // libsumo::TraCICollision
    std::string collider, victim, colliderType, victimType;
    double colliderSpeed, victimSpeed;
    std::string type, lane;
    double pos;
};

struct JunctionFoe {  // libsumo::TraCIJunctionFoe
    std::string foeId;
    double egoDist, foeDist, egoExitDist, foeExitDist;
    std::string egoLane, foeLane;
    bool egoResponse, foeResponse;
};

struct Connection {  // libsumo::TraCIConnection (no base class, no virtual members)
    std::string approachedLane;
    bool hasPrio, isOpen, hasFoe;
    std::string approachedInternal, state, direction;
    double length;
};

using Str = const std::string&;
using IdListFn = std::vector<std::string> (*)();
using PositionFn = Position (*)(Str);
using DoubleFn = double (*)(Str);
using IntFn = int (*)(Str);
using StringFn = std::string (*)(Str);
using LeaderFn = std::pair<std::string, double> (*)(Str, double);
using NextTLSFn = std::vector<NextTLS> (*)(Str);
using FoesFn = std::vector<JunctionFoe> (*)(Str, double);
using DrivingDistanceFn = double (*)(Str, Str, double, int);
using TimeFn = double (*)();
using CollisionsFn = std::vector<CollisionData> (*)();
using LinksFn = std::vector<Connection> (*)(Str);
using IdsOfFn = std::vector<std::string> (*)(Str);
using StepFn = void (*)(double);
using SetAccelFn = void (*)(Str, double, double);
using ChangeLaneFn = void (*)(Str, int, double);

#define STR_ARG "ERKNSt7__cxx1112basic_stringIcSt11char_traitsIcESaIcEEE"

struct Api {
    IdListFn vehicle_ids;
    PositionFn position3d;
    DoubleFn speed, accel, angle, min_gap, distance, allowed_speed;
    LeaderFn leader;
    NextTLSFn next_tls;
    FoesFn junction_foes;
    StringFn lane_id, road_id, tls_state;
    IntFn lane_index, tls_phase;
    DrivingDistanceFn driving_distance;
    DoubleFn tls_next_switch;
    TimeFn time;
    CollisionsFn collisions;
    IdListFn arrived, teleporting;
    // the minor turn's foes (turn())
    DoubleFn lane_position, lane_length;
    LinksFn next_links, lane_links;
    IdsOfFn internal_foes, lane_vehicles;
    IdListFn lane_ids;
    // advance(): the ego's acceleration for the tick, and the step itself
    SetAccelFn set_accel;
    ChangeLaneFn change_lane;
    StepFn sim_step;
};

Api g_api;
bool g_bound = false;

template <typename Fn>
bool find(void* handle, const char* symbol, Fn& out) {
    out = reinterpret_cast<Fn>(dlsym(handle, symbol));
    return out != nullptr;
}

PyObject* bind(PyObject*, PyObject* arg) {
    const char* path = PyUnicode_AsUTF8(arg);
    if (path == nullptr) return nullptr;
    g_bound = false;
    void* h = dlopen(path, RTLD_NOW | RTLD_NOLOAD);
    if (h == nullptr) Py_RETURN_FALSE;
    Api a{};
    bool ok = find(h, "_ZN7libsumo7Vehicle9getIDListB5cxx11Ev", a.vehicle_ids)
        && find(h, "_ZN7libsumo7Vehicle13getPosition3D" STR_ARG, a.position3d)
        && find(h, "_ZN7libsumo7Vehicle8getSpeed" STR_ARG, a.speed)
        && find(h, "_ZN7libsumo7Vehicle15getAcceleration" STR_ARG, a.accel)
        && find(h, "_ZN7libsumo7Vehicle8getAngle" STR_ARG, a.angle)
        && find(h, "_ZN7libsumo7Vehicle9getMinGap" STR_ARG, a.min_gap)
        && find(h, "_ZN7libsumo7Vehicle11getDistance" STR_ARG, a.distance)
        && find(h, "_ZN7libsumo7Vehicle15getAllowedSpeed" STR_ARG, a.allowed_speed)
        && find(h, "_ZN7libsumo7Vehicle9getLeader" STR_ARG "d", a.leader)
        && find(h, "_ZN7libsumo7Vehicle10getNextTLS" STR_ARG, a.next_tls)
        && find(h, "_ZN7libsumo7Vehicle15getJunctionFoes" STR_ARG "d", a.junction_foes)
        && find(h, "_ZN7libsumo7Vehicle9getLaneID" STR_ARG, a.lane_id)
        && find(h, "_ZN7libsumo7Vehicle9getRoadID" STR_ARG, a.road_id)
        && find(h, "_ZN7libsumo7Vehicle12getLaneIndex" STR_ARG, a.lane_index)
        && find(h, "_ZN7libsumo7Vehicle18getDrivingDistance" STR_ARG "S8_di", a.driving_distance)
        && find(h, "_ZN7libsumo12TrafficLight22getRedYellowGreenState" STR_ARG, a.tls_state)
        && find(h, "_ZN7libsumo12TrafficLight8getPhase" STR_ARG, a.tls_phase)
        && find(h, "_ZN7libsumo12TrafficLight13getNextSwitch" STR_ARG, a.tls_next_switch)
        && find(h, "_ZN7libsumo10Simulation7getTimeEv", a.time)
        && find(h, "_ZN7libsumo10Simulation13getCollisionsEv", a.collisions)
        && find(h, "_ZN7libsumo10Simulation16getArrivedIDListB5cxx11Ev", a.arrived)
        && find(h, "_ZN7libsumo10Simulation25getStartingTeleportIDListB5cxx11Ev", a.teleporting)
        && find(h, "_ZN7libsumo7Vehicle15getLanePosition" STR_ARG, a.lane_position)
        && find(h, "_ZN7libsumo4Lane9getLength" STR_ARG, a.lane_length)
        && find(h, "_ZN7libsumo7Vehicle12getNextLinks" STR_ARG, a.next_links)
        && find(h, "_ZN7libsumo4Lane8getLinks" STR_ARG, a.lane_links)
        && find(h, "_ZN7libsumo4Lane15getInternalFoes" STR_ARG, a.internal_foes)
        && find(h, "_ZN7libsumo4Lane21getLastStepVehicleIDs" STR_ARG, a.lane_vehicles)
        && find(h, "_ZN7libsumo4Lane9getIDListB5cxx11Ev", a.lane_ids)
        && find(h, "_ZN7libsumo7Vehicle15setAcceleration" STR_ARG "dd", a.set_accel)
        && find(h, "_ZN7libsumo7Vehicle10changeLane" STR_ARG "id", a.change_lane)
        && find(h, "_ZN7libsumo10Simulation4stepEd", a.sim_step);
    dlclose(h);  // drops only our reference; the module stays loaded by Python
    if (!ok) Py_RETURN_FALSE;
    g_api = a;
    g_bound = true;
    Py_RETURN_TRUE;
}

// The tick rules' inputs and state (functions in _capture_rules.h).
struct Rules {  // a session's fixed inputs: SessionConfig's limits and the network's lanes and programs
    long stall_ticks = 0, idle_ticks = 0, max_steps = 0;
    double clear_tls_m = 0, clear_leader_m = 0, tick_s = 0;
    std::unordered_map<std::string, long> lane_counts;  // edge id -> its lane count
    std::unordered_map<std::string, std::vector<std::pair<double, std::string>>> programs;  // (duration, state)
    // the reward's weights (shaping.RewardConfig, in rules_new()'s order) and red_approach_yellow
    double progress_per_m = 0, time_per_tick = 0, idle_per_tick = 0, jerk = 0, ttc_margin_s = 0, ttc = 0;
    double red_margin_mps2 = 0, red_approach = 0, overspeed = 0, emergency_brake = 0;
    double success = 0, collision = 0, red_light = 0, stalled = 0;
    bool red_approach_yellow = false;
    // a controlled ego's action set (tickrules.drive_accel) and the controllers' limits (shaping's constants)
    struct Action {
        double accel, target;  // target NaN: no target speed
        bool follows_leader;
        long lane_change, skill;  // skill 0 none, 1 line, 2 follow
    };
    std::vector<Action> actions;
    double max_accel = 0, max_brake = 0, speed_gain = 0, idm_gap = 0, idm_headway = 0, idm_comfort = 0;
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
    // the ego record's values (tickrules.RECORD_FIELDS): the last ego tick's, and the state they follow from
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

const char kCapsule[] = "drivelog.ingest._capture.Capture";

void destroy(PyObject* capsule) {
    delete static_cast<Capture*>(PyCapsule_GetPointer(capsule, kCapsule));
}

PyObject* make(PyObject*, PyObject* args) {
    const char *ego, *to_edge;
    double to_pos, leader_lookahead, foe_lookahead, radius;
    double near_scale, speed_scale;
    Py_ssize_t nearest;
    PyObject* tls_ids;
    if (!PyArg_ParseTuple(args, "ssddddnddO!", &ego, &to_edge, &to_pos, &leader_lookahead, &foe_lookahead,
                          &radius, &nearest, &near_scale, &speed_scale, &PyList_Type, &tls_ids))
        return nullptr;
    auto* c = new Capture();
    c->ego_id = ego;
    c->to_edge = to_edge;
    c->to_pos = to_pos;
    c->leader_lookahead = leader_lookahead;
    c->foe_lookahead = foe_lookahead;
    c->has_radius = !std::isnan(radius);
    c->radius = static_cast<float>(radius);
    c->nearest = nearest > 0 ? static_cast<size_t>(nearest) : 0;
    c->near_scale = near_scale;
    c->speed_scale = speed_scale;
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(tls_ids); ++i) {
        const char* s = PyUnicode_AsUTF8(PyList_GET_ITEM(tls_ids, i));
        if (s == nullptr) {
            delete c;
            return nullptr;
        }
        c->tls_ids.emplace_back(s);
    }
    c->tls_state_objs.assign(c->tls_ids.size(), nullptr);
    c->tls_state_strs.assign(c->tls_ids.size(), std::string());
    PyObject* capsule = PyCapsule_New(c, kCapsule, destroy);
    if (capsule == nullptr) delete c;
    return capsule;
}

double clip1(double v) { return v < -1.0 ? -1.0 : (1.0 < v ? 1.0 : v); }  // Python's min(v, 1.0) on NaN

// shaping.near_features from the columns of the last tick (m actors) and the ego's state.
void near_features(Capture& c, size_t m) {
    c.features.clear();
    const float* b = c.block.data();
    const float ex = static_cast<float>(c.ego_state[0]), ey = static_cast<float>(c.ego_state[1]);
    const double head = c.ego_state[5] * (M_PI / 180.0);
    const double sin_h = std::sin(head), cos_h = std::cos(head);
    for (size_t j : c.near) {
        const double dx = static_cast<float>(b[j] - ex), dy = static_cast<float>(b[m + j] - ey);
        const double speed = b[3 * m + j];
        c.features.push_back(clip1((dx * sin_h + dy * cos_h) / c.near_scale));
        c.features.push_back(clip1((dy * sin_h - dx * cos_h) / c.near_scale));
        c.features.push_back((speed - c.ego_state[3]) / c.speed_scale);
    }
    for (size_t j = c.near.size(); j < c.nearest; ++j) {
        c.features.push_back(1.0);
        c.features.push_back(1.0);
        c.features.push_back(0.0);
    }
}

bool contains(const std::vector<std::string>& ids, const std::string& id) {
    return std::find(ids.begin(), ids.end(), id) != ids.end();
}

// The libsumo calls; no Python objects are touched here (the GIL is released).
// Every vehicle's position, speed, acceleration and angle (``whole``), or only the ego's (a lean tick: the
// same getters on the ego alone); the ego's index in ``c.ids`` (``c.ids.size()`` if it is not in the network).
size_t read_vehicles(Capture& c, bool whole) {
    const Api& a = g_api;
    c.ids = a.vehicle_ids();
    const size_t n = c.ids.size();
    const size_t k = static_cast<size_t>(std::find(c.ids.begin(), c.ids.end(), c.ego_id) - c.ids.begin());
    if (!whole) {
        if (k < n) {
            const Position p = a.position3d(c.ego_id);
            c.ego_state[0] = p.x, c.ego_state[1] = p.y, c.ego_state[2] = p.z;
            c.ego_state[3] = a.speed(c.ego_id), c.ego_state[4] = a.accel(c.ego_id), c.ego_state[5] = a.angle(c.ego_id);
        }
        return k;
    }
    for (auto* v : {&c.x, &c.y, &c.z, &c.speed, &c.accel, &c.angle}) v->resize(n);
    for (size_t i = 0; i < n; ++i) {
        const std::string& id = c.ids[i];
        Position p = a.position3d(id);
        c.x[i] = p.x, c.y[i] = p.y, c.z[i] = p.z;
        c.speed[i] = a.speed(id);
        c.accel[i] = a.accel(id);
        c.angle[i] = a.angle(id);
    }
    if (k < n) {
        c.ego_state[0] = c.x[k], c.ego_state[1] = c.y[k], c.ego_state[2] = c.z[k];
        c.ego_state[3] = c.speed[k], c.ego_state[4] = c.accel[k], c.ego_state[5] = c.angle[k];
    }
    return k;
}

// The actor columns of every vehicle but the ego (``k``) within the radius, and the nearest ones' features.
void actor_block(Capture& c, size_t k) {
    const size_t n = c.ids.size();
    const double ex = c.ego_state[0], ey = c.ego_state[1];
    std::vector<float> dist;
    dist.reserve(n);
    for (size_t i = 0; i < n; ++i) {
        if (i == k) continue;
        const float d = static_cast<float>(std::hypot(c.x[i] - ex, c.y[i] - ey));
        if (c.has_radius && !(d <= c.radius)) continue;
        c.kept.push_back(i);
        dist.push_back(d);
    }
    const size_t m = c.kept.size();
    c.block.resize(kRows * m);
    float* b = c.block.data();
    for (size_t j = 0; j < m; ++j) {
        const size_t i = c.kept[j];
        b[j] = static_cast<float>(c.x[i]);
        b[m + j] = static_cast<float>(c.y[i]);
        b[2 * m + j] = static_cast<float>(c.z[i]);
        b[3 * m + j] = static_cast<float>(c.speed[i]);
        b[4 * m + j] = static_cast<float>(c.accel[i]);
        b[5 * m + j] = static_cast<float>(c.angle[i]);
        b[6 * m + j] = dist[j];
    }
    const size_t take = std::min(c.nearest, m);
    if (take) {
        c.near.resize(m);
        for (size_t j = 0; j < m; ++j) c.near[j] = j;
        auto closer = [&dist](size_t p, size_t q) { return dist[p] < dist[q] || (dist[p] == dist[q] && p < q); };
        std::partial_sort(c.near.begin(), c.near.begin() + take, c.near.end(), closer);
        c.near.resize(take);
    }
    near_features(c, m);
}

// The tick's state. ``whole``: every vehicle, the actor columns, the junction foes and every light's state; a lean
// tick (a held tick nobody observes or builds records of) reads only what the tick rules use: the ego's own
// values, its leader, next light and lane, the collisions, arrivals and teleports (the same values either way).
void gather(Capture& c, bool whole = true) {
    const Api& a = g_api;
    const size_t k = read_vehicles(c, whole);
    const size_t n = c.ids.size();
    c.has_ego = k < n;
    c.kept.clear();
    c.near.clear();
    c.block.clear();
    c.has_leader = c.has_tls = c.has_foe = false;
    if (c.has_ego) {
        if (whole) actor_block(c, k);
        const std::string& ego = c.ego_id;
        std::pair<std::string, double> leader = a.leader(ego, c.leader_lookahead);
        if (!leader.first.empty()) {
            // getLeader returns the next vehicle on the ego's own lane however far: one beyond the lookahead
            // is no leader (the Python path's `gap <= leader_lookahead_m`, false for NaN as here)
            const double gap = leader.second + a.min_gap(ego);
            if (gap <= c.leader_lookahead) {
                c.has_leader = true;
                c.leader_gap = gap;
                c.leader_speed = a.speed(leader.first);
                c.leader_id = std::move(leader.first);
            }
        }
        std::vector<NextTLS> ahead = a.next_tls(ego);
        if (!ahead.empty()) {
            c.has_tls = true;
            c.tls = ahead[0];
            c.next_switch = a.tls_next_switch(c.tls.id);
            c.phase = a.tls_phase(c.tls.id);
            c.now = a.time();
        }
        std::vector<JunctionFoe> foes = whole ? a.junction_foes(ego, c.foe_lookahead) : std::vector<JunctionFoe>();
        double best = INFINITY;
        for (const JunctionFoe& f : foes) {
            double s = 0.0;
            for (size_t i = 0; i < n; ++i) {
                if (c.ids[i] == f.foeId) {
                    s = c.speed[i];
                    break;
                }
            }
            const double v = s < 0.5 ? 0.5 : s;  // Python's max(s, 0.5), NaN included
            const double t = f.foeDist / v;
            if (t < best) {
                best = t;
                c.has_foe = true;
                c.foe_ego_dist = f.egoDist, c.foe_time = t, c.foe_yield = f.egoResponse;
                c.foe_ego_exit = f.egoExitDist, c.foe_clear = f.foeExitDist / v;
            }
        }
        c.lane = a.lane_id(ego);
        c.road = a.road_id(ego);
        c.lane_index = a.lane_index(ego);
        c.driving_distance = a.driving_distance(ego, c.to_edge, c.to_pos, 0);
        c.distance = a.distance(ego);
        c.allowed_speed = a.allowed_speed(ego);
    }
    c.tls_states.resize(whole ? c.tls_ids.size() : 0);  // lean: crossed_red reads the one light it needs
    for (size_t i = 0; i < c.tls_states.size(); ++i) c.tls_states[i] = a.tls_state(c.tls_ids[i]);
    c.hits.clear();
    for (CollisionData& h : a.collisions())
        if (h.collider == c.ego_id || h.victim == c.ego_id) c.hits.push_back(std::move(h));
    c.arrived = contains(a.arrived(), c.ego_id);
    c.teleporting = contains(a.teleporting(), c.ego_id);
}

#include "_capture_results.h"

Capture* get(PyObject* capsule) {
    return static_cast<Capture*>(PyCapsule_GetPointer(capsule, kCapsule));
}

// Runs body() (libsumo calls only, no Python objects) with the GIL released; a C++ exception from a getter
// becomes a RuntimeError and false.
template <typename Body>
bool released(Body&& body) {
    return call_nogil(std::forward<Body>(body), "unknown C++ exception in a libsumo getter");
}

PyObject* tick(PyObject*, PyObject* capsule) {
    if (!g_bound) {
        PyErr_SetString(PyExc_RuntimeError, "_capture.bind() has not found libsumo");
        return nullptr;
    }
    Capture* c = get(capsule);
    if (c == nullptr) return nullptr;
    if (!released([c] { gather(*c); })) return nullptr;
    return result(*c);
}

PyObject* columns(PyObject*, PyObject* args) {
    PyObject *capsule, *out;
    if (!PyArg_ParseTuple(args, "OO", &capsule, &out)) return nullptr;
    Capture* c = get(capsule);
    if (c == nullptr) return nullptr;
    Py_buffer view;
    if (PyObject_GetBuffer(out, &view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return nullptr;
    const size_t want = c->block.size() * sizeof(float);
    const bool fits = view.itemsize == 4 && view.format != nullptr && std::string(view.format) == "f"
        && static_cast<size_t>(view.len) == want;
    if (fits && want) std::copy(c->block.begin(), c->block.end(), static_cast<float*>(view.buf));
    PyBuffer_Release(&view);
    if (!fits) {
        PyErr_SetString(PyExc_ValueError, "columns(): out must be a C-contiguous float32 array of shape (7, m)");
        return nullptr;
    }
    Py_RETURN_NONE;
}

#include "_capture_turn.h"

#include "_capture_rules.h"

PyMethodDef methods[] = {
    {"bind", bind, METH_O, "bind(path) -> bool: find the libsumo getters in the loaded _libsumo at path."},
    {"new", make, METH_VARARGS,
     "new(ego, to_edge, to_pos, leader_lookahead, foe_lookahead, radius, nearest, near_scale, speed_scale, "
     "tls_ids) -> capsule: an episode's capture (radius NaN: every vehicle)."},
    {"tick", tick, METH_O, "tick(capture) -> tuple: gather this tick's state with the GIL released."},
    {"columns", columns, METH_VARARGS, "columns(capture, out): copy the last tick's (7, m) float32 columns."},
    {"rules_new", rules_new, METH_VARARGS,
     "rules_new(stall_ticks, idle_ticks, max_steps, clear_tls_m, clear_leader_m, tick_s, lane_counts, programs, "
     "weights, red_approach_yellow, actions, limits) -> capsule: a session's tick rules, reward and actions."},
    {"attach_rules", attach_rules, METH_VARARGS, "attach_rules(capture, rules): the rules advance/collect apply."},
    {"advance", advance, METH_VARARGS,
     "advance(capture, step, action, decision, observe, lean=False) -> tuple: apply the ego's action (-1: none), "
     "step SUMO, gather, apply the rules, observe when asked or on the last tick; lean (not observed): only "
     "the rules' inputs read (the ego's own values, no other vehicle, light or junction foe), no actors, lights "
     "or foe in the result, unless the tick ends the episode (then read whole)."},
    {"collect", collect, METH_VARARGS,
     "collect(capture, step, arrived) -> tuple: gather, apply the rules, observe."},
    {"attach_observe", attach_observe, METH_VARARGS,
     "attach_observe(capture, turn_net, xmin, ymin, xmax, ymax, route_total_m): the observation's inputs."},
    {"turn_new", turn_new, METH_VARARGS,
     "turn_new(lookahead_m, time_cap_s, foes_cap) -> capsule: one network's minor-turn caches."},
    {"turn", turn, METH_VARARGS,
     "turn(turn_net, ego, lane) -> (turn_foe_time, turn_foes, turn_distance) or None (no minor turn ahead)."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_capture", "One tick of SUMO state, gathered in C++.", -1, methods};

}  // namespace

PyMODINIT_FUNC PyInit__capture(void) { return PyModule_Create(&module); }
