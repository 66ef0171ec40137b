// Shared by drivelog's libsumo extensions (ingest/_sumostep.cpp, ingest/_capture.cpp): run C++ that calls
// libsumo with Python's GIL released, and turn any C++ exception it throws into a Python RuntimeError.
#ifndef DRIVELOG_INGEST_NOGIL_H
#define DRIVELOG_INGEST_NOGIL_H

#ifndef PY_SSIZE_T_CLEAN
#define PY_SSIZE_T_CLEAN
#endif
#include <Python.h>

#include <exception>
#include <string>

// Runs fn() (libsumo calls only, no Python objects) with the GIL released. A C++ exception becomes a
// RuntimeError with its message (``unknown``'s for one that is not a std::exception) and false.
template <typename Fn>
bool call_nogil(Fn&& fn, const char* unknown) {
    std::string error;
    bool failed = false;
    Py_BEGIN_ALLOW_THREADS
    try {
        fn();
    } catch (const std::exception& exc) {
        failed = true;
        error = exc.what();
    } catch (...) {
        failed = true;
        error = unknown;
    }
    Py_END_ALLOW_THREADS
    if (failed) PyErr_SetString(PyExc_RuntimeError, error.c_str());
    return !failed;
}

#endif  // DRIVELOG_INGEST_NOGIL_H
