/* Region decoding of a JPEG with libjpeg-turbo's libjpeg API: only the rows and columns a crop
 * needs go through the inverse DCT, upsampling and colour conversion (jpeg_crop_scanline and
 * jpeg_skip_scanlines), and nothing below the region is read at all.
 *
 * No maintained Python binding exposes partial decompression (simplejpeg, PyTurboJPEG, imagecodecs,
 * OpenCV and Pillow decode whole images or crop losslessly in the DCT domain), hence this small
 * module. hodata.jpegregion is its Python face and falls back to a full decode when the module was
 * not built (no C compiler or no libjpeg headers at install time).
 *
 * Errors: libjpeg's error_exit must not return, so it longjmps back here and the call raises
 * ValueError; warnings (corrupt entropy data that libjpeg recovers from) are ignored, as OpenCV
 * ignores them. The image's declared size is checked against the caller's before any buffer is
 * sized by it, so a hostile header cannot make this allocate more than the caller expects.
 *
 * Memory: libjpeg's own working memory (for a progressive JPEG, the whole image's DCT
 * coefficients: 2 bytes a pixel a component) is capped by max_memory_to_use, which
 * set_memory_limit() sets for every later call. libjpeg-turbo's memory manager has no backing
 * store, so a decode that would need more fails with an error instead of allocating it.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <setjmp.h>
#include <stdio.h>
#include <string.h>

#include <jpeglib.h>

struct region_error {
    struct jpeg_error_mgr pub;
    jmp_buf jump;
    char message[JMSG_LENGTH_MAX];
};

static void region_error_exit(j_common_ptr cinfo)
{
    struct region_error *err = (struct region_error *)cinfo->err;
    (*cinfo->err->format_message)(cinfo, err->message);
    longjmp(err->jump, 1);
}

/* Bytes of working memory libjpeg may use per decode (0: no cap); see set_memory_limit. */
static long memory_limit = 0;

static void region_ignore_warning(j_common_ptr cinfo, int level)
{
    (void)cinfo;
    (void)level;
}

/* A zeroed decompressor whose errors longjmp to err->jump (set by the caller) and whose warnings
 * are ignored. */
static void region_setup(struct jpeg_decompress_struct *cinfo, struct region_error *err)
{
    memset(cinfo, 0, sizeof(*cinfo));
    cinfo->err = jpeg_std_error(&err->pub);
    err->pub.error_exit = region_error_exit;
    err->pub.emit_message = region_ignore_warning;
    err->message[0] = '\0';
}

static PyObject *decode_region(PyObject *self, PyObject *args, PyObject *kwargs)
{
    (void)self;
    static char *keywords[] = {"data", "x0", "y0", "x1", "y1", "width", "height", "denom", "channels", NULL};
    Py_buffer data;
    int x0, y0, x1, y1, width, height, denom = 1, channels = 3;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "y*iiiiii|ii", keywords, &data, &x0, &y0, &x1, &y1,
                                     &width, &height, &denom, &channels))
        return NULL;
    if (denom != 1 && denom != 2 && denom != 4 && denom != 8) {
        PyBuffer_Release(&data);
        PyErr_SetString(PyExc_ValueError, "denom must be 1, 2, 4 or 8");
        return NULL;
    }
    if (channels != 3 && channels != 4) {
        PyBuffer_Release(&data);
        PyErr_SetString(PyExc_ValueError, "channels must be 3 or 4");
        return NULL;
    }

    /* volatile: these change between setjmp and a possible longjmp */
    struct jpeg_decompress_struct cinfo;
    struct region_error err;
    PyObject *volatile out = NULL;
    volatile int created = 0;
    JDIMENSION xoff = 0, cropped_width = 0;
    int rows = 0, out_w = 0, out_h = 0;

    region_setup(&cinfo, &err);
    if (setjmp(err.jump)) {
        if (created)
            jpeg_destroy_decompress(&cinfo);
        Py_XDECREF(out);
        PyBuffer_Release(&data);
        PyErr_Format(PyExc_ValueError, "JPEG does not decode: %s", err.message);
        return NULL;
    }
    jpeg_create_decompress(&cinfo);
    created = 1;
    cinfo.mem->max_memory_to_use = memory_limit;
    jpeg_mem_src(&cinfo, (const unsigned char *)data.buf, (unsigned long)data.len);
    jpeg_read_header(&cinfo, TRUE);
    if ((int)cinfo.image_width != width || (int)cinfo.image_height != height) {
        jpeg_destroy_decompress(&cinfo);
        PyBuffer_Release(&data);
        PyErr_Format(PyExc_ValueError, "JPEG is %ux%u, expected %dx%d", cinfo.image_width, cinfo.image_height,
                     width, height);
        return NULL;
    }
    if (cinfo.jpeg_color_space != JCS_YCbCr && cinfo.jpeg_color_space != JCS_GRAYSCALE) {
        jpeg_destroy_decompress(&cinfo);
        PyBuffer_Release(&data);
        PyErr_SetString(PyExc_ValueError, "JPEG colour space is neither YCbCr nor greyscale");
        return NULL;
    }
    /* OpenCV's channel order; greyscale is replicated. BGRX (channels = 4) pads each pixel with a
     * fourth byte of no defined value: OpenCV's bilinear warp of 4-channel pixels is vectorised
     * and of 3-channel ones is not, so a padded region warps in ~0.7x the time, to the same
     * three channels. */
    cinfo.out_color_space = channels == 4 ? JCS_EXT_BGRX : JCS_EXT_BGR;
    cinfo.scale_num = 1;
    cinfo.scale_denom = (unsigned int)denom;
    jpeg_calc_output_dimensions(&cinfo);
    out_w = (int)cinfo.output_width;
    out_h = (int)cinfo.output_height;
    if (x0 < 0) x0 = 0;
    if (y0 < 0) y0 = 0;
    if (x1 > out_w) x1 = out_w;
    if (y1 > out_h) y1 = out_h;
    if (x1 <= x0 || y1 <= y0) {
        jpeg_destroy_decompress(&cinfo);
        PyBuffer_Release(&data);
        PyErr_SetString(PyExc_ValueError, "region lies outside the image");
        return NULL;
    }

    jpeg_start_decompress(&cinfo);
    xoff = (JDIMENSION)x0;
    cropped_width = (JDIMENSION)(x1 - x0);
    if (xoff != 0 || cropped_width != cinfo.output_width)
        jpeg_crop_scanline(&cinfo, &xoff, &cropped_width);  /* moves xoff left to an iMCU boundary */
    rows = y1 - y0;
    out = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)cropped_width * channels * rows);
    if (out == NULL) {
        jpeg_destroy_decompress(&cinfo);
        PyBuffer_Release(&data);
        return NULL;
    }
    {
        unsigned char *volatile dst = (unsigned char *)PyByteArray_AS_STRING(out);
        const size_t stride = (size_t)cropped_width * (size_t)channels;
        /* libjpeg's calls below can longjmp; the GIL is taken back on that path too */
        PyThreadState *state = PyEval_SaveThread();
        if (setjmp(err.jump)) {
            PyEval_RestoreThread(state);
            jpeg_destroy_decompress(&cinfo);
            Py_XDECREF(out);
            PyBuffer_Release(&data);
            PyErr_Format(PyExc_ValueError, "JPEG does not decode: %s", err.message);
            return NULL;
        }
        if (y0 > 0)
            jpeg_skip_scanlines(&cinfo, (JDIMENSION)y0);
        while ((int)cinfo.output_scanline < y1) {
            JSAMPROW row = dst + (size_t)((int)cinfo.output_scanline - y0) * stride;
            jpeg_read_scanlines(&cinfo, &row, 1);
        }
        jpeg_abort_decompress(&cinfo);  /* the rows below the region are never read */
        PyEval_RestoreThread(state);
    }
    jpeg_destroy_decompress(&cinfo);
    PyBuffer_Release(&data);
    return Py_BuildValue("Niiii", out, (int)xoff, y0, (int)cropped_width, rows);
}

/* check_jpeg(data) -> (width, height, multiple_scans): everything libjpeg validates before a
 * single-scan JPEG's entropy-coded data — markers, tables, frame and scan header (the tables are
 * checked when decompression starts) — without decoding pixels. A progressive or multi-scan JPEG
 * has further scan headers inside that data: it is only header-checked here and multiple_scans
 * is true (the caller decodes it). ValueError where libjpeg reports an error. */
static PyObject *check_jpeg(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer data;
    if (!PyArg_ParseTuple(args, "y*", &data))
        return NULL;
    struct jpeg_decompress_struct cinfo;
    struct region_error err;
    volatile int created = 0;
    unsigned int width = 0, height = 0;
    int multiple_scans = 0;

    region_setup(&cinfo, &err);
    PyThreadState *state = PyEval_SaveThread();
    if (setjmp(err.jump)) {
        if (created)
            jpeg_destroy_decompress(&cinfo);
        PyEval_RestoreThread(state);
        PyBuffer_Release(&data);
        PyErr_Format(PyExc_ValueError, "%s", err.message);
        return NULL;
    }
    jpeg_create_decompress(&cinfo);
    created = 1;
    cinfo.mem->max_memory_to_use = memory_limit;
    jpeg_mem_src(&cinfo, (const unsigned char *)data.buf, (unsigned long)data.len);
    jpeg_read_header(&cinfo, TRUE);
    width = cinfo.image_width;
    height = cinfo.image_height;
    multiple_scans = jpeg_has_multiple_scans(&cinfo) ? 1 : 0;
    if (!multiple_scans) {
        cinfo.scale_num = 1;
        cinfo.scale_denom = 8;
        jpeg_start_decompress(&cinfo);  /* reads no entropy-coded data for a single scan */
    }
    jpeg_abort_decompress(&cinfo);
    jpeg_destroy_decompress(&cinfo);
    PyEval_RestoreThread(state);
    PyBuffer_Release(&data);
    return Py_BuildValue("IIO", width, height, multiple_scans ? Py_True : Py_False);
}

/* set_memory_limit(nbytes) -> previous limit: the cap on libjpeg's working memory per decode. */
static PyObject *set_memory_limit(PyObject *self, PyObject *args)
{
    (void)self;
    long limit = 0;
    if (!PyArg_ParseTuple(args, "l", &limit))
        return NULL;
    if (limit < 0) {
        PyErr_SetString(PyExc_ValueError, "memory limit must be >= 0 (0: no cap)");
        return NULL;
    }
    long previous = memory_limit;
    memory_limit = limit;
    return PyLong_FromLong(previous);
}

static PyMethodDef methods[] = {
    {"set_memory_limit", set_memory_limit, METH_VARARGS,
     "set_memory_limit(nbytes) -> previous\n\nCap libjpeg's working memory in every later decode at nbytes\n"
     "(0: no cap); a JPEG that needs more fails to decode with libjpeg's message."},
    {"check_jpeg", check_jpeg, METH_VARARGS,
     "check_jpeg(data) -> (width, height, multiple_scans)\n\nlibjpeg's validation of everything before a\n"
     "single-scan JPEG's entropy-coded data (a multi-scan one: its header only, and multiple_scans is\n"
     "True); ValueError with libjpeg's message otherwise."},
    {"decode_region", (PyCFunction)(void (*)(void))decode_region, METH_VARARGS | METH_KEYWORDS,
     "decode_region(data, x0, y0, x1, y1, width, height, denom=1, channels=3) -> (bytearray, x, y, w, h)\n\n"
     "BGR pixels (channels=4: BGRX, the fourth byte undefined) of rows y0..y1-1 and (at least)\n"
     "columns x0..x1-1 of the JPEG decoded at 1/denom scale; x <= x0 is where the returned columns\n"
     "start (an iMCU boundary). width and height are the full-size image's expected dimensions.\n"
     "ValueError when the bytes do not decode."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_jpegregion", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__jpegregion(void)
{
    return PyModule_Create(&module);
}
