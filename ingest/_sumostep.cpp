// drivelog.ingest._sumostep: libsumo's simulation step with the GIL released.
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
// Callers must not call other libsumo functions from other threads while step() runs (drivelog only calls
// libsumo from the thread that owns the session).

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>

#include <exception>
#include <string>

namespace {

using StepFn = void (*)(double);
StepFn g_step = nullptr;

const char kStepSymbol[] = "_ZN7libsumo10Simulation4stepEd";  // libsumo::Simulation::step(double)

PyObject* bind(PyObject*, PyObject* arg) {
    const char* path = PyUnicode_AsUTF8(arg);
    if (path == nullptr) return nullptr;
    void* handle = dlopen(path, RTLD_NOW | RTLD_NOLOAD);
    if (handle == nullptr) {
        g_step = nullptr;
        Py_RETURN_FALSE;
    }
    g_step = reinterpret_cast<StepFn>(dlsym(handle, kStepSymbol));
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
    std::string error;
    bool failed = false;
    Py_BEGIN_ALLOW_THREADS
    try {
        g_step(target);
    } catch (const std::exception& exc) {
        failed = true;
        error = exc.what();
    } catch (...) {
        failed = true;
        error = "unknown C++ exception in libsumo::Simulation::step";
    }
    Py_END_ALLOW_THREADS
    if (failed) {
        PyErr_SetString(PyExc_RuntimeError, error.c_str());
        return nullptr;
    }
    Py_RETURN_NONE;
}

PyMethodDef methods[] = {
    {"bind", bind, METH_O, "bind(path) -> bool: find libsumo::Simulation::step in the loaded _libsumo at path."},
    {"step", step, METH_O, "step(time) -> None: libsumo.simulationStep(time) with the GIL released."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_sumostep", "libsumo's step with the GIL released.", -1, methods};

}  // namespace

PyMODINIT_FUNC PyInit__sumostep(void) { return PyModule_Create(&module); }
