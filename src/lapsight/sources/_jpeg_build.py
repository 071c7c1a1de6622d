"""The build of ``lapsight.sources._libjpeg``: a small compiled extension (cffi, API mode) over
libjpeg-turbo's own libjpeg API, which decodes only a region of a baseline JPEG.

Hand-written because no well-kept library does it: OpenCV's ``imdecode`` decodes whole images
(or whole images scaled down), PyTurboJPEG 2 needs TurboJPEG 3 (Debian 12 ships 2.1) and its
``crop`` is a lossless transform, not a cropped decode, and simplejpeg only scales. libjpeg-turbo
(1.5 and later) has the two calls this needs: ``jpeg_crop_scanline`` (decompress a band of
columns: the IDCT and the colour conversion are skipped outside it) and ``jpeg_skip_scanlines``
(skip rows: they are entropy-decoded but not transformed); a decode stops (``jpeg_abort``) after
the last row asked for. :mod:`lapsight.sources.jpeg` is its Python side.

``setup.py`` builds it at install time (``cffi_modules``); it needs a C compiler and libjpeg's
headers (Debian's ``libjpeg62-turbo-dev``, which ``make`` installs). Without it lapsight decodes
whole frames with OpenCV.
"""

from __future__ import annotations

from cffi import FFI

CDEF = """
int lj_header(const unsigned char *buf, unsigned long len, int *info, char *msg, int msglen);
int lj_decode(const unsigned char *buf, unsigned long len, unsigned char *out, long stride,
              int x0, int x1, const int *rows, int nrows, int *warnings,
              char *msg, int msglen);
"""

SOURCE = r"""
#include <stdio.h>
#include <string.h>
#include <setjmp.h>
#include <jpeglib.h>

/* libjpeg reports a fatal error through error_exit, which must not return: jump back to the
   call, with the message. Warnings (corrupt data that libjpeg decodes anyway, e.g. a premature
   end of the data filled with grey) are counted, never printed. */
struct lj_err { struct jpeg_error_mgr pub; jmp_buf jump; char *msg; int msglen; };

static void lj_error_exit(j_common_ptr c) {
    struct lj_err *e = (struct lj_err *)c->err;
    char text[JMSG_LENGTH_MAX];
    (*c->err->format_message)(c, text);
    snprintf(e->msg, (size_t)e->msglen, "%s", text);
    longjmp(e->jump, 1);
}

static void lj_emit(j_common_ptr c, int level) {
    if (level < 0) c->err->num_warnings++;
}

/* The error manager of one call (its setjmp stays in the caller: a jump back into a function
   that has returned is undefined). */
static void lj_errors(struct jpeg_decompress_struct *d, struct lj_err *e, char *msg, int msglen) {
    d->err = jpeg_std_error(&e->pub);
    e->pub.error_exit = lj_error_exit;
    e->pub.emit_message = lj_emit;
    e->msg = msg;
    e->msglen = msglen;
}

/* The header: info = width, height, progressive, arithmetic-coded, components, the iMCU's
   width and height (px), the JPEG's colour space. 0, or -1 with msg. */
int lj_header(const unsigned char *buf, unsigned long len, int *info, char *msg, int msglen) {
    struct jpeg_decompress_struct d;
    struct lj_err e;
    lj_errors(&d, &e, msg, msglen);
    if (setjmp(e.jump)) {
        jpeg_destroy_decompress(&d);
        return -1;
    }
    jpeg_create_decompress(&d);
    jpeg_mem_src(&d, buf, len);
    jpeg_read_header(&d, TRUE);
    info[0] = (int)d.image_width;
    info[1] = (int)d.image_height;
    info[2] = d.progressive_mode;
    info[3] = d.arith_code;
    info[4] = d.num_components;
    info[5] = d.max_h_samp_factor * DCTSIZE;
    info[6] = d.max_v_samp_factor * DCTSIZE;
    info[7] = (int)d.jpeg_color_space;
    jpeg_destroy_decompress(&d);
    return 0;
}

/* Decode columns [x0, x1) of the rows [rows[2k], rows[2k + 1]) (ascending, disjoint) into out:
   BGR, the whole image's size, a row every stride bytes. libjpeg widens the columns to the
   iMCU's bounds; the first column written is returned (-1 with msg on an error). The caller
   asks for a margin of an iMCU about what it needs (an upsampler may read a neighbour) and
   keeps only what is inside it. *warnings: libjpeg's count of corrupt-data warnings. */
int lj_decode(const unsigned char *buf, unsigned long len, unsigned char *out, long stride,
              int x0, int x1, const int *rows, int nrows, int *warnings,
              char *msg, int msglen) {
    struct jpeg_decompress_struct d;
    struct lj_err e;
    JDIMENSION xoff, width;
    JSAMPROW row;
    int k, r0, r1, ret;
    lj_errors(&d, &e, msg, msglen);
    *warnings = 0;
    if (setjmp(e.jump)) {
        *warnings = (int)e.pub.num_warnings;
        jpeg_destroy_decompress(&d);
        return -1;
    }
    jpeg_create_decompress(&d);
    jpeg_mem_src(&d, buf, len);
    jpeg_read_header(&d, TRUE);
    d.out_color_space = JCS_EXT_BGR;
    d.dct_method = JDCT_ISLOW;
    /* The chroma replicated, not interpolated ("fancy" upsampling): FFmpeg's MJPEG decoder,
       which OpenCV's VideoCapture reads files with, does the same, so the bands' colours are
       those the tracker has always been measured on (within 4 levels: the IDCTs differ). */
    d.do_fancy_upsampling = FALSE;
    jpeg_start_decompress(&d);
    if (x0 < 0) x0 = 0;
    if (x1 > (int)d.output_width) x1 = (int)d.output_width;
    if (x1 <= x0) {
        jpeg_abort_decompress(&d);
        jpeg_destroy_decompress(&d);
        return x0;
    }
    xoff = (JDIMENSION)x0;
    width = (JDIMENSION)(x1 - x0);
    if (xoff != 0 || width != d.output_width) jpeg_crop_scanline(&d, &xoff, &width);
    for (k = 0; k < nrows; k++) {
        r0 = rows[2 * k];
        r1 = rows[2 * k + 1];
        if (r1 > (int)d.output_height) r1 = (int)d.output_height;
        if (r0 < (int)d.output_scanline) r0 = (int)d.output_scanline;
        if (r0 > (int)d.output_scanline)
            jpeg_skip_scanlines(&d, (JDIMENSION)r0 - d.output_scanline);
        while ((int)d.output_scanline < r1) {
            row = out + (size_t)d.output_scanline * (size_t)stride + (size_t)xoff * 3;
            if (jpeg_read_scanlines(&d, &row, 1) != 1) break;
        }
    }
    ret = (int)xoff;
    *warnings = (int)e.pub.num_warnings;
    if (d.output_scanline < d.output_height)
        jpeg_abort_decompress(&d);
    else
        jpeg_finish_decompress(&d);
    *warnings = (int)e.pub.num_warnings;
    jpeg_destroy_decompress(&d);
    return ret;
}
"""

ffibuilder = FFI()
ffibuilder.cdef(CDEF)
ffibuilder.set_source("lapsight.sources._libjpeg", SOURCE, libraries=["jpeg"])

if __name__ == "__main__":  # a build by hand: python src/lapsight/sources/_jpeg_build.py
    ffibuilder.compile(verbose=True)
