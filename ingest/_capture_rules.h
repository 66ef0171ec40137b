// The tick rules of drivelog.ingest._capture: what the session's raw tick says, from the gathered state.
//
// Included by _capture.cpp inside its anonymous namespace, after gather(); its state (Rules, Ruled) is declared
// there, before Capture, which holds an episode's Ruled. It is
// drivelog.ingest.sim.tickrules.PythonRules.apply, comparison for comparison, so both paths give the same raw
// tick bit for bit (tests/test_tickrules.py runs both on every tick of whole episodes): the leader, the next
// light's state, distance and countdown over its fixed program, the lane and its edge's lane count, the route
// left, a red-light crossing, the stopped and idle counters, and the outcome. Python's min()/max() return
// their first argument unless the second compares greater/less, NaN included, and are written out as such.

double signal_change_s(const Rules& r, const std::string& tls, long link, char state, double phase_left,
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

bool red_char(char c) { return c == 'r' || c == 'R'; }

// Session's crossing rule: entering a junction (normal lane -> internal lane) through a link whose light was
// red on the tick before and is red now.
bool crossed_red(Capture& c, Ruled& e) {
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
    while (i < c.tls_ids.size() && c.tls_ids[i] != prev.id) ++i;
    state = i < c.tls_ids.size() ? c.tls_states[i] : g_api.tls_state(prev.id);
    return red_char(prev.state) && prev.tlIndex >= 0 && prev.tlIndex < static_cast<int>(state.size())
        && red_char(state[prev.tlIndex]);
}

int outcome_of(const Rules& r, const Capture& c, const Ruled& e, bool reached, long step) {
    if (!c.hits.empty()) return kCollision;
    if (e.red) return kRedLight;
    if (reached) return kSuccess;
    if (!c.has_ego || e.stopped >= r.stall_ticks || e.idle >= r.idle_ticks || c.teleporting) return kStalled;
    if (step >= r.max_steps - 1) return kTimeout;
    return kNone;
}

// arrived: -1 as SUMO reports it, 0/1 as given (the episode's first tick says 0).
void apply_rules(const Rules& r, Capture& c, Ruled& e, long step, int arrived_flag) {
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

PyObject* rules_new(PyObject*, PyObject* args) {
    auto* r = new Rules();
    PyObject *lane_counts, *programs;
    if (!PyArg_ParseTuple(args, "llldddO!O!", &r->stall_ticks, &r->idle_ticks, &r->max_steps, &r->clear_tls_m,
                          &r->clear_leader_m, &r->tick_s, &PyDict_Type, &lane_counts, &PyDict_Type, &programs)
        || !read_rules(*r, lane_counts, programs)) {
        delete r;
        return nullptr;
    }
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

// The ego's acceleration for the coming tick (accel NaN: none, SUMO drives), one simulation step, then the
// tick's state and rules, all with the GIL released.
PyObject* advance(PyObject*, PyObject* args) {
    PyObject* capsule;
    long step;
    double accel;
    if (!PyArg_ParseTuple(args, "Old", &capsule, &step, &accel)) return nullptr;
    Capture* c = ruled_capture(capsule);
    if (c == nullptr) return nullptr;
    if (!released([c, step, accel] {
            if (!std::isnan(accel)) g_api.set_accel(c->ego_id, accel, c->rules->tick_s);
            g_api.sim_step(0.0);
            gather(*c);
            apply_rules(*c->rules, *c, c->ruled, step, -1);
        }))
        return nullptr;
    return ruled_result(*c);
}

// The tick's state and rules without a step (an episode's first tick: arrived 0).
PyObject* collect(PyObject*, PyObject* args) {
    PyObject* capsule;
    long step;
    int arrived;
    if (!PyArg_ParseTuple(args, "Oli", &capsule, &step, &arrived)) return nullptr;
    Capture* c = ruled_capture(capsule);
    if (c == nullptr) return nullptr;
    if (!released([c, step, arrived] {
            gather(*c);
            apply_rules(*c->rules, *c, c->ruled, step, arrived);
        }))
        return nullptr;
    return ruled_result(*c);
}
