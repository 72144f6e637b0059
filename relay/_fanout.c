/* relay._fanout: write one prebuilt frame to many sockets in one call.
 *
 * The hub's live path writes the same bytes to every subscriber of a variant. From Python
 * each write costs a call into the event loop's transport on top of the kernel's send();
 * here the loop over the sockets runs in C, with the GIL released once for all of them.
 *
 * send_all(fds, data) -> list[tuple[int, int]]
 *     fds:  a list (or tuple) of socket file descriptors, each non-blocking, each owned by
 *           a transport whose write buffer is empty (the caller's guarantee: nothing
 *           else is waiting to go out on that socket, so these bytes come next).
 *     data: the bytes to write (any object with the buffer protocol).
 *     Returns the sockets that did not take the whole of ``data``, as (index into fds,
 *     result): result >= 0 is how many bytes the socket took (a partial write, possibly 0),
 *     result < 0 is -errno (EAGAIN: its kernel buffer is full; EPIPE, ECONNRESET, ...).
 *     The caller hands the rest to the transport, which buffers it or reports the error
 *     as it would have for its own write. The common case returns an empty list.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <sys/socket.h>
#include <sys/types.h>

#ifndef MSG_NOSIGNAL
#define MSG_NOSIGNAL 0
#endif

static PyObject *
send_all(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "send_all(fds, data) takes exactly 2 arguments");
        return NULL;
    }
    PyObject *seq = PySequence_Fast(args[0], "send_all: fds must be a list or tuple of ints");
    if (seq == NULL) {
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0) {
        Py_DECREF(seq);
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    int *fds = NULL;
    Py_ssize_t *sent = NULL;
    if (n > 0) {
        fds = PyMem_New(int, n);
        sent = PyMem_New(Py_ssize_t, n);
        if (fds == NULL || sent == NULL) {
            PyErr_NoMemory();
            goto done;
        }
    }
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t i = 0; i < n; i++) {
        long fd = PyLong_AsLong(items[i]);
        if (fd == -1 && PyErr_Occurred()) {
            goto done;
        }
        if (fd < 0 || fd > INT_MAX) {
            PyErr_Format(PyExc_ValueError, "send_all: fds[%zd] = %ld is not a descriptor", i,
                         fd);
            goto done;
        }
        fds[i] = (int)fd;
    }

    const char *buf = (const char *)view.buf;
    size_t len = (size_t)view.len;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        ssize_t r;
        do {
            r = send(fds[i], buf, len, MSG_DONTWAIT | MSG_NOSIGNAL);
        } while (r < 0 && errno == EINTR);
        sent[i] = r < 0 ? -(Py_ssize_t)errno : (Py_ssize_t)r;
    }
    Py_END_ALLOW_THREADS

    result = PyList_New(0);
    if (result == NULL) {
        goto done;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (sent[i] == (Py_ssize_t)len) {
            continue;
        }
        PyObject *pair = Py_BuildValue("(nn)", i, sent[i]);
        if (pair == NULL || PyList_Append(result, pair) < 0) {
            Py_XDECREF(pair);
            Py_CLEAR(result);
            goto done;
        }
        Py_DECREF(pair);
    }

done:
    PyMem_Free(fds);
    PyMem_Free(sent);
    PyBuffer_Release(&view);
    Py_DECREF(seq);
    return result;
}

static PyMethodDef fanout_methods[] = {
    {"send_all", (PyCFunction)(void (*)(void))send_all, METH_FASTCALL,
     "send_all(fds, data) -> [(index, result), ...] for the sockets that did not take all "
     "of data (result: bytes taken, or -errno)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef fanout_module = {
    PyModuleDef_HEAD_INIT,
    "relay._fanout",
    "One prebuilt frame written to many sockets in one call (the hub's live path).",
    -1,
    fanout_methods,
};

PyMODINIT_FUNC
PyInit__fanout(void)
{
    return PyModule_Create(&fanout_module);
}
