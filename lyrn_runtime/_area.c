/* The integer-factor area resize of lyrn_runtime.preprocess, in C, with the BGR -> RGB swap.
 *
 * A crop of (ky * S_out) x (kx * S_out) pixels shrunk to S_out x S_out by OpenCV's INTER_AREA averages
 * each kx x ky block. OpenCV takes its generic per-pixel path for every factor but 2 x 2 (0.5-0.7 ms for
 * the 768 x 768 crop of the 1280 x 768 camera on two cores); this loop sums the rows of a block into a
 * uint16 row (contiguous, vectorised by the compiler), then the columns, and maps each block sum through
 * a lookup table that holds OpenCV's rounding of sum / (kx * ky) (built by lyrn_runtime.preprocess.area_lut,
 * checked against cv2.resize by tests/runtime/test_area_resize.py). The output is the same bytes as
 * cv2.resize + cv2.cvtColor(BGR2RGB).
 *
 * area_rgb(frame, out, H, W, S, x0, y0, kx, ky, lut) -> None
 *   frame: C-contiguous (H, W, 3) uint8 BGR, read only (the buffer's length is checked against H * W * 3).
 *   out: writable C-contiguous (S, S, 3) uint8; receives the RGB block means of the crop whose top-left
 *        pixel is (x0, y0) and whose size is (kx * S) x (ky * S); the crop must lie inside the frame.
 *   lut: bytes-like of at least 255 * kx * ky + 1 bytes: the rounded mean of every block sum.
 *
 * The GIL is released while the loop runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <stdlib.h>

static void
area_loop(const uint8_t *frame, Py_ssize_t row_bytes, uint8_t *out, Py_ssize_t S, Py_ssize_t x0,
          Py_ssize_t y0, Py_ssize_t kx, Py_ssize_t ky, const uint8_t *lut, uint16_t *acc)
{
    const Py_ssize_t n = S * kx * 3; /* bytes of one crop row */
    for (Py_ssize_t oy = 0; oy < S; oy++) {
        const uint8_t *row = frame + (y0 + oy * ky) * row_bytes + x0 * 3;
        for (Py_ssize_t i = 0; i < n; i++)
            acc[i] = row[i];
        for (Py_ssize_t dy = 1; dy < ky; dy++) {
            row += row_bytes;
            for (Py_ssize_t i = 0; i < n; i++)
                acc[i] = (uint16_t)(acc[i] + row[i]);
        }
        uint8_t *o = out + oy * S * 3;
        for (Py_ssize_t ox = 0; ox < S; ox++) {
            const uint16_t *a = acc + ox * kx * 3;
            uint32_t b = 0, g = 0, r = 0;
            for (Py_ssize_t dx = 0; dx < kx; dx++) {
                b += a[3 * dx];
                g += a[3 * dx + 1];
                r += a[3 * dx + 2];
            }
            o[3 * ox] = lut[r];
            o[3 * ox + 1] = lut[g];
            o[3 * ox + 2] = lut[b];
        }
    }
}

static PyObject *
area_rgb(PyObject *self, PyObject *args)
{
    Py_buffer fb, ob, lb;
    Py_ssize_t H, W, S, x0, y0, kx, ky;
    if (!PyArg_ParseTuple(args, "y*w*nnnnnnny*", &fb, &ob, &H, &W, &S, &x0, &y0, &kx, &ky, &lb))
        return NULL;
    PyObject *result = NULL;
    uint16_t *acc = NULL;
    if (H < 1 || W < 1 || S < 1 || fb.len != H * W * 3 || ob.len != S * S * 3) {
        PyErr_SetString(PyExc_ValueError, "area_rgb: frame must hold H * W * 3 bytes and out S * S * 3");
        goto done;
    }
    if (kx < 1 || ky < 1 || kx > 257 || ky > 257 || x0 < 0 || y0 < 0 || x0 + kx * S > W || y0 + ky * S > H) {
        PyErr_SetString(PyExc_ValueError, "area_rgb: the crop does not lie inside the frame");
        goto done;
    }
    if (lb.len < 255 * kx * ky + 1) {
        PyErr_SetString(PyExc_ValueError, "area_rgb: lut is shorter than 255 * kx * ky + 1");
        goto done;
    }
    acc = (uint16_t *)malloc((size_t)(S * kx * 3) * sizeof(uint16_t));
    if (acc == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    area_loop((const uint8_t *)fb.buf, W * 3, (uint8_t *)ob.buf, S, x0, y0, kx, ky, (const uint8_t *)lb.buf,
              acc);
    Py_END_ALLOW_THREADS
    Py_INCREF(Py_None);
    result = Py_None;
done:
    free(acc);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&ob);
    PyBuffer_Release(&lb);
    return result;
}

static PyMethodDef methods[] = {
    {"area_rgb", area_rgb, METH_VARARGS,
     "area_rgb(frame, out, H, W, S, x0, y0, kx, ky, lut): the integer-factor area resize of a crop, "
     "BGR -> RGB."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_area", NULL, -1, methods};

PyMODINIT_FUNC
PyInit__area(void)
{
    return PyModule_Create(&module);
}
