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
// plain function pointers). The structs libsumo returns by value are mirrored member for member in
// _capture_api.h (the build needs no SUMO headers); the mangled names pin the C++11 std::string ABI libsumo's
// wheels use, and any symbol that is missing makes bind() return False, so drivelog falls back to the
// pure-Python capture (drivelog.ingest.sim.capture), which produces the same values bit for bit.
//
// Values are exactly what the Python path computes: every getter's double is kept as a double until the one
// rounding to float32 the recorded columns have; the ego-distance column is hypot() of double differences
// rounded to float32 (as numpy's float64 hypot stored into a float32 array), the radius filter compares in
// float32 (numpy 2 casts the Python float to the array's dtype), the nearest actors are ordered by
// (float32 distance, index) as the Python selection's sort is, and the junction foe's time is
// foeDist / max(speed, 0.5) in double with Python's max() on NaN. The observation's nearest-actor features
// (drivelog.ingest.sim.shaping.near_features) are float32 offsets (float32 column minus the ego's coordinate
// rounded to float32, as numpy 2 computes array - Python float) rotated in double with libm's sin and cos of
// angle * (pi / 180) (math.radians); the build keeps sin and cos separate calls (-fno-builtin-sin/cos: no
// sincos fusion) and multiply-adds unfused (-ffp-contract=off), so each value is the Python expression's.
//
// Callers must not call libsumo from another thread while tick() runs (drivelog calls libsumo only from the
// thread that owns the session).
//
// The parts, each a self-contained header in namespace drivelog::capture: _capture_api.h (the libsumo mirrors
// and getter table), _capture_state.h (Rules, Ruled, Capture), _capture_gather.h (one tick's state),
// _capture_turn.h (the minor turn's foes), _capture_rules.h (the tick rules and the observation),
// _capture_results.h and _capture_fields.h (the named records returned, classes of
// drivelog.ingest.sim.tick_records). This file binds libsumo and defines the module's functions.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <utility>

#include "_capture_api.h"
#include "_capture_fields.h"
#include "_capture_gather.h"
#include "_capture_results.h"
#include "_capture_rules.h"
#include "_capture_state.h"
#include "_capture_turn.h"

namespace {

using namespace drivelog::capture;

#define STR_ARG "ERKNSt7__cxx1112basic_stringIcSt11char_traitsIcESaIcEEE"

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

Capture* get(PyObject* capsule) {
    return static_cast<Capture*>(PyCapsule_GetPointer(capsule, kCapsule));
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

// The extension's functions: a session's rules (rules_new), attached to an episode's capture (attach_rules),
// applied each tick (advance, collect).

const char kRulesCapsule[] = "drivelog.ingest._capture.Rules";

void destroy_rules(PyObject* capsule) {
    delete static_cast<Rules*>(PyCapsule_GetPointer(capsule, kRulesCapsule));
}

// programs: {tls id: [(duration, state), ...]}; lane_counts: {edge id: lanes}.
bool read_rules(Rules& r, PyObject* lane_counts, PyObject* programs) {
    PyObject *key, *value;
    Py_ssize_t pos = 0;
    while (PyDict_Next(lane_counts, &pos, &key, &value)) {
        const char* id = PyUnicode_AsUTF8(key);
        const long n = PyLong_AsLong(value);
        if (id == nullptr || (n == -1 && PyErr_Occurred())) return false;
        r.lane_counts[id] = n;
    }
    pos = 0;
    while (PyDict_Next(programs, &pos, &key, &value)) {
        const char* id = PyUnicode_AsUTF8(key);
        if (id == nullptr || !PyList_Check(value)) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "rules_new(): a program must be a list");
            return false;
        }
        auto& phases = r.programs[id];
        for (Py_ssize_t i = 0; i < PyList_GET_SIZE(value); ++i) {
            double duration;
            const char* state;
            if (!PyArg_ParseTuple(PyList_GET_ITEM(value, i), "ds", &duration, &state)) return false;
            phases.emplace_back(duration, state);
        }
    }
    return true;
}

// actions: [(accel, target speed or NaN, follows leader, lane change, skill code, braking limit, gentle), ...].
bool read_actions(Rules& r, PyObject* actions) {
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(actions); ++i) {
        Rules::Action a{};
        int follows = 0, gentle = 0;
        if (!PyArg_ParseTuple(PyList_GET_ITEM(actions, i), "ddplldp", &a.accel, &a.target, &follows, &a.lane_change,
                              &a.skill, &a.brake, &gentle))
            return false;
        a.follows_leader = follows != 0;
        a.gentle = gentle != 0;
        r.actions.push_back(a);
    }
    return true;
}

// A Rules member read by name from a set-up dict (rules_new()'s weights and constants).
struct Named {
    const char* name;
    double Rules::*member;
};

// The reward's weights: shaping.RewardConfig's float fields.
const Named kWeights[] = {
    {"progress_per_m", &Rules::progress_per_m}, {"time_per_tick", &Rules::time_per_tick},
    {"idle_per_tick", &Rules::idle_per_tick}, {"jerk", &Rules::jerk}, {"ttc_margin_s", &Rules::ttc_margin_s},
    {"ttc", &Rules::ttc}, {"red_margin_mps2", &Rules::red_margin_mps2}, {"red_approach", &Rules::red_approach},
    {"overspeed", &Rules::overspeed}, {"emergency_brake", &Rules::emergency_brake}, {"success", &Rules::success},
    {"collision", &Rules::collision}, {"red_light", &Rules::red_light}, {"stalled", &Rules::stalled},
};

// The Python constants the rules use (drivelog.ingest.sim.tickrules.RULE_CONSTANTS), none restated here.
const Named kConstants[] = {
    {"max_accel", &Rules::max_accel}, {"max_brake", &Rules::max_brake}, {"speed_gain", &Rules::speed_gain},
    {"gentle_gain", &Rules::gentle_gain}, {"gentle_settle", &Rules::gentle_settle}, {"idm_gap_m", &Rules::idm_gap}, {"idm_headway_s", &Rules::idm_headway},
    {"idm_comfort_decel", &Rules::idm_comfort}, {"emergency_brake_mps2", &Rules::emergency_brake_mps2},
    {"leader_lookahead_m", &Rules::leader_lookahead_m}, {"foe_time_cap_s", &Rules::foe_time_cap_s},
    {"tls_eta_cap_s", &Rules::tls_eta_cap_s}, {"stop_decel_cap", &Rules::stop_decel_cap},
    {"ttc_cap_s", &Rules::ttc_cap_s},
};

// Every name of ``table`` from dict ``values`` (floats), and no other key: a KeyError names what is missing or
// extra, so the Python and C++ lists cannot drift apart silently.
template <size_t N>
bool read_named(Rules& r, PyObject* values, const Named (&table)[N], const char* what) {
    for (const Named& n : table) {
        PyObject* v = PyDict_GetItemString(values, n.name);
        if (v == nullptr) {
            PyErr_Format(PyExc_KeyError, "rules_new(): %s has no %s", what, n.name);
            return false;
        }
        const double d = PyFloat_AsDouble(v);
        if (d == -1.0 && PyErr_Occurred()) return false;
        r.*n.member = d;
    }
    if (PyDict_Size(values) != static_cast<Py_ssize_t>(N)) {
        PyErr_Format(PyExc_KeyError, "rules_new(): %s has %zd entries, the rules read %zu", what,
                     PyDict_Size(values), N);
        return false;
    }
    return true;
}

PyObject* rules_new(PyObject*, PyObject* args) {
    auto* r = new Rules();
    PyObject *lane_counts, *programs, *actions, *weights, *constants;
    int yellow = 0;
    if (!PyArg_ParseTuple(args, "llldddO!O!O!pO!O!", &r->stall_ticks, &r->idle_ticks, &r->max_steps, &r->clear_tls_m,
                          &r->clear_leader_m, &r->tick_s, &PyDict_Type, &lane_counts, &PyDict_Type, &programs,
                          &PyDict_Type, &weights, &yellow, &PyList_Type, &actions, &PyDict_Type, &constants)
        || !read_rules(*r, lane_counts, programs) || !read_actions(*r, actions)
        || !read_named(*r, weights, kWeights, "weights") || !read_named(*r, constants, kConstants, "constants")) {
        delete r;
        return nullptr;
    }
    r->red_approach_yellow = yellow != 0;
    PyObject* capsule = PyCapsule_New(r, kRulesCapsule, destroy_rules);
    if (capsule == nullptr) delete r;
    return capsule;
}

PyObject* attach_rules(PyObject*, PyObject* args) {
    PyObject *capsule, *rules;
    if (!PyArg_ParseTuple(args, "OO", &capsule, &rules)) return nullptr;
    Capture* c = get(capsule);
    auto* r = static_cast<Rules*>(PyCapsule_GetPointer(rules, kRulesCapsule));
    if (c == nullptr || r == nullptr) return nullptr;
    Py_INCREF(rules);
    Py_XDECREF(c->rules_owner);
    c->rules_owner = rules;
    c->rules = r;
    c->ruled = Ruled();
    Py_RETURN_NONE;
}

Capture* ruled_capture(PyObject* capsule) {
    if (!g_bound) {
        PyErr_SetString(PyExc_RuntimeError, "_capture.bind() has not found libsumo");
        return nullptr;
    }
    Capture* c = get(capsule);
    if (c != nullptr && c->rules == nullptr) {
        PyErr_SetString(PyExc_RuntimeError, "attach_rules() has not been called on this capture");
        return nullptr;
    }
    return c;
}

// The ego's action for the coming tick (-1: none, SUMO drives; a lane change only on a decision tick), one
// simulation step, then the tick's state, rules and observation, all with the GIL released; ``lean``: the result
// without the actors and lights (ruled_result) unless the tick ends the episode.
PyObject* advance(PyObject*, PyObject* args) {
    PyObject* capsule;
    long step, action;
    int decision, observe, lean = 0;
    if (!PyArg_ParseTuple(args, "Ollpp|p", &capsule, &step, &action, &decision, &observe, &lean)) return nullptr;
    Capture* c = ruled_capture(capsule);
    if (c == nullptr) return nullptr;
    if (action >= static_cast<long>(c->rules->actions.size())) {
        PyErr_SetString(PyExc_IndexError, "advance(): action out of the rules' action set");
        return nullptr;
    }
    if (!released([c, step, action, decision, observe, lean] {
            if (action >= 0) {
                const Rules::Action& a = c->rules->actions[action];
                if (a.lane_change != 0 && decision) change_lane(*c->rules, *c, a.lane_change);
                g_api.set_accel(c->ego_id, drive_accel(*c->rules, a, c->ruled), c->rules->tick_s);
            }
            g_api.sim_step(0.0);
            ruled_tick(*c, step, -1, observe != 0, lean != 0);
        }))
        return nullptr;
    return ruled_result(*c, lean != 0);
}

// The tick's state, rules and observation without a step (an episode's first tick: arrived 0).
PyObject* collect(PyObject*, PyObject* args) {
    PyObject* capsule;
    long step;
    int arrived;
    if (!PyArg_ParseTuple(args, "Oli", &capsule, &step, &arrived)) return nullptr;
    Capture* c = ruled_capture(capsule);
    if (c == nullptr) return nullptr;
    if (!released([c, step, arrived] { ruled_tick(*c, step, arrived, true); })) return nullptr;
    return ruled_result(*c);
}

// The observation's inputs beyond the tick's state: the minor turn's caches, the network's bounds, the
// episode's route length (as Session.assemble normalises progress by it).
PyObject* attach_observe(PyObject*, PyObject* args) {
    PyObject *capsule, *turn;
    Observing o;
    if (!PyArg_ParseTuple(args, "OOddddd", &capsule, &turn, &o.xmin, &o.ymin, &o.xmax, &o.ymax, &o.route_total))
        return nullptr;
    Capture* c = get(capsule);
    o.turn = static_cast<TurnNet*>(PyCapsule_GetPointer(turn, kTurnCapsule));
    if (c == nullptr || o.turn == nullptr) return nullptr;
    Py_INCREF(turn);
    o.turn_owner = turn;
    Py_XDECREF(c->observing.turn_owner);
    c->observing = o;
    Py_RETURN_NONE;
}

PyMethodDef methods[] = {
    {"bind", bind, METH_O, "bind(path) -> bool: find the libsumo getters in the loaded _libsumo at path."},
    {"new", make, METH_VARARGS,
     "new(ego, to_edge, to_pos, leader_lookahead, foe_lookahead, radius, nearest, near_scale, speed_scale, "
     "tls_ids) -> capsule: an episode's capture (radius NaN: every vehicle)."},
    {"tick", tick, METH_O, "tick(capture) -> CapturedTick: gather this tick's state with the GIL released."},
    {"columns", columns, METH_VARARGS, "columns(capture, out): copy the last tick's (7, m) float32 columns."},
    {"rules_new", rules_new, METH_VARARGS,
     "rules_new(stall_ticks, idle_ticks, max_steps, clear_tls_m, clear_leader_m, tick_s, lane_counts, programs, "
     "weights, red_approach_yellow, actions, constants) -> capsule: a session's tick rules, reward and actions "
     "(weights: RewardConfig's floats by name; constants: tickrules.RULE_CONSTANTS)."},
    {"attach_rules", attach_rules, METH_VARARGS, "attach_rules(capture, rules): the rules advance/collect apply."},
    {"advance", advance, METH_VARARGS,
     "advance(capture, step, action, decision, observe, lean=False) -> RuledTick: apply the ego's action (-1: none), "
     "step SUMO, gather, apply the rules, observe when asked or on the last tick; lean (not observed): only "
     "the rules' inputs read (the ego's own values, no other vehicle, light or junction foe), no actors, lights "
     "or foe in the result, unless the tick ends the episode (then read whole)."},
    {"collect", collect, METH_VARARGS,
     "collect(capture, step, arrived) -> RuledTick: gather, apply the rules, observe."},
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

// The module, once the records' classes are loaded (load_records(): an ImportError if they and the C++ disagree).
PyMODINIT_FUNC PyInit__capture(void) {
    if (!drivelog::capture::load_records()) return nullptr;
    return PyModule_Create(&module);
}
