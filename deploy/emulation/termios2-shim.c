/*
 * termios2-shim: lets the aarch64 serial-ingress open a pseudo-terminal under
 * Debian 12's qemu-aarch64-static (QEMU 7.2), for the emulated replay only
 * (scripts/pi-emulated-replay.sh). Never installed, never on a Pi.
 *
 * Why: the serialport crate sets the baud rate on Linux through the termios2
 * ioctls (TCGETS2/TCSETS2, arbitrary rates via BOTHER). QEMU 7.2's user-mode
 * emulation does not translate them and answers ENOSYS ("Function not
 * implemented"), so opening any port fails. A real Pi kernel implements them.
 * This library, preloaded into the emulated process, maps them onto the plain
 * TCGETS/TCSETS ioctls, which QEMU does translate: the first 36 bytes of
 * struct termios2 are the kernel's struct termios, and a pty ignores the line
 * speed, so only the two speed fields are kept here (what was last set).
 *
 * Build: aarch64-linux-gnu-gcc -shared -fPIC -O2 -o termios2-shim.so termios2-shim.c -ldl
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <string.h>

/* asm-generic ioctl numbers (aarch64). */
#define TCGETS 0x5401UL
#define TCSETS 0x5402UL
#define TCSETSW 0x5403UL
#define TCSETSF 0x5404UL
#define TCGETS2 0x802c542aUL
#define TCSETS2 0x402c542bUL
#define TCSETSW2 0x402c542cUL
#define TCSETSF2 0x402c542dUL
#define CBAUD 0010017U
#define BOTHER 0010000U
#define B115200 0010002U

struct termios2 {
    unsigned int c_iflag, c_oflag, c_cflag, c_lflag;
    unsigned char c_line;
    unsigned char c_cc[19];
    unsigned int c_ispeed, c_ospeed;
};

static unsigned int ispeed = 115200, ospeed = 115200;

int ioctl(int fd, unsigned long request, ...)
{
    static int (*real)(int, unsigned long, ...);
    va_list ap;
    va_start(ap, request);
    void *arg = va_arg(ap, void *);
    va_end(ap);
    if (!real)
        real = (int (*)(int, unsigned long, ...))dlsym(RTLD_NEXT, "ioctl");
    if (request == TCGETS2) {
        struct termios2 *t = arg;
        int r = real(fd, TCGETS, arg);
        if (r == 0) {
            t->c_cflag = (t->c_cflag & ~CBAUD) | BOTHER;
            t->c_ispeed = ispeed;
            t->c_ospeed = ospeed;
        }
        return r;
    }
    if (request == TCSETS2 || request == TCSETSW2 || request == TCSETSF2) {
        struct termios2 t;
        memcpy(&t, arg, sizeof t);
        ispeed = t.c_ispeed;
        ospeed = t.c_ospeed;
        t.c_cflag = (t.c_cflag & ~CBAUD) | B115200;
        unsigned long plain = request == TCSETS2 ? TCSETS : request == TCSETSW2 ? TCSETSW : TCSETSF;
        return real(fd, plain, &t);
    }
    return real(fd, request, arg);
}
