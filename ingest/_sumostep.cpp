// drivelog.ingest._sumostep: libsumo's simulation step and load with the GIL released.
//
// libsumo's SWIG wrapper holds the GIL for the whole of simulationStep (~0.5-1 ms of C++ per tick on our
// scenarios), so no other Python thread can run while SUMO computes. The recorder encodes and writes the
// previous tick on a second thread; for that to overlap with SUMO, the step must release the GIL.
//
// We do not link against libsumo: bind() looks the already-loaded _libsumo extension up with
// dlopen(RTLD_NOLOAD) and takes the address of libsumo::Simulation::step(double). step() calls it between
// Py_BEGIN/END_ALLOW_THREADS and turns any C++ exception (libsumo::TraCIException, ProcessError, all
// std::exceptions) into a Python RuntimeError, so an error in SUMO is an error, never an abort.
//
// load() does the same for libsumo::Simulation::load(args), which libsumo's start and load both come down to
// (parsing the network and routes, ~30-60 ms): a rollout prepared ahead on another thread (train/sources/sim.py)
// does not hold the learner's thread up meanwhile.
//
// Callers must not call other libsumo functions from other threads while step() or load() runs (drivelog
// calls libsumo only from the thread that owns the session at the time; a prepared session changes hands once
// its thread has finished).

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>

#include <exception>
#include <string>
#include <vector>

#include "_nogil.h"

namespace {

using StepFn = void (*)(double);
using LoadFn = void (*)(const std::vector<std::string>&);
StepFn g_step = nullptr;
LoadFn g_load = nullptr;

const char kStepSymbol[] = "_ZN7libsumo10Simulation4stepEd";  // libsumo::Simulation::step(double)
// libsumo::Simulation::load(std::vector<std::string> const&): what libsumo.start and libsumo.load call
const char kLoadSymbol[] =
    "_ZN7libsumo10Simulation4loadERKSt6vectorINSt7__cxx1112basic_stringIcSt11char_traitsIcESaIcEEESaIS7_EE";

PyObject* bind(PyObject*, PyObject* arg) {
    const char* path = PyUnicode_AsUTF8(arg);
    if (path == nullptr) return nullptr;
    void* handle = dlopen(path, RTLD_NOW | RTLD_NOLOAD);
    if (handle == nullptr) {
        g_step = nullptr;
        Py_RETURN_FALSE;
    }
    g_step = reinterpret_cast<StepFn>(dlsym(handle, kStepSymbol));
    g_load = reinterpret_cast<LoadFn>(dlsym(handle, kLoadSymbol));
    dlclose(handle);  // drops only our reference; the module stays loaded by Python
    if (g_step == nullptr) Py_RETURN_FALSE;
    Py_RETURN_TRUE;
}

PyObject* step(PyObject*, PyObject* arg) {
    if (g_step == nullptr) {
        PyErr_SetString(PyExc_RuntimeError, "_sumostep.bind() has not found libsumo");
        return nullptr;
    }
    double target = PyFloat_AsDouble(arg);
    if (target == -1.0 && PyErr_Occurred()) return nullptr;
    if (!call_nogil([target] { g_step(target); }, "unknown C++ exception in libsumo::Simulation::step")) {
        return nullptr;
    }
    Py_RETURN_NONE;
}

PyObject* load(PyObject*, PyObject* arg) {
    if (g_load == nullptr) {
        PyErr_SetString(PyExc_RuntimeError, "_sumostep.bind() has not found libsumo::Simulation::load");
        return nullptr;
    }
    PyObject* seq = PySequence_Fast(arg, "load() takes a list of str");
    if (seq == nullptr) return nullptr;
    std::vector<std::string> args;
    const Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    args.reserve(static_cast<size_t>(n));
    for (Py_ssize_t i = 0; i < n; ++i) {
        Py_ssize_t size = 0;
        const char* text = PyUnicode_AsUTF8AndSize(PySequence_Fast_GET_ITEM(seq, i), &size);
        if (text == nullptr) {
            Py_DECREF(seq);
            return nullptr;
        }
        args.emplace_back(text, static_cast<size_t>(size));
    }
    Py_DECREF(seq);
    if (!call_nogil([&args] { g_load(args); }, "unknown C++ exception in libsumo::Simulation::load")) {
        return nullptr;
    }
    Py_RETURN_NONE;
}

PyObject* can_load(PyObject*, PyObject*) { return PyBool_FromLong(g_load != nullptr); }

PyMethodDef methods[] = {
    {"bind", bind, METH_O, "bind(path) -> bool: find libsumo::Simulation::step in the loaded _libsumo at path."},
    {"step", step, METH_O, "step(time) -> None: libsumo.simulationStep(time) with the GIL released."},
    {"load", load, METH_O, "load(args) -> None: libsumo.load(args) (SUMO options, no binary) with the GIL released."},
    {"can_load", can_load, METH_NOARGS, "can_load() -> bool: bind() found libsumo::Simulation::load."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_sumostep", "libsumo's step and load with the GIL released.", -1, methods};

}  // namespace

PyMODINIT_FUNC PyInit__sumostep(void) { return PyModule_Create(&module); }
