/* LD_PRELOAD shim for running an aarch64 libtorch under qemu-user on an x86-64 host.
 *
 * qemu-user before 8.1 passes the host's /proc/cpuinfo through to the guest; libtorch's CPU probe
 * (pytorch/cpuinfo) then finds no ARM processor in it and dereferences NULL during start-up.  This
 * shim makes open/openat/fopen of "/proc/cpuinfo" open the file named by NMPCGEN_FAKE_CPUINFO
 * instead (an aarch64 /proc/cpuinfo); every other path is untouched.  Test support only: it is
 * never part of an artefact. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <fcntl.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>

static const char *redirect(const char *path)
{
    const char *fake;
    if (path != NULL && strcmp(path, "/proc/cpuinfo") == 0 && (fake = getenv("NMPCGEN_FAKE_CPUINFO")) != NULL)
        return fake;
    return path;
}

static mode_t mode_arg(int flags, va_list ap)
{
    return (flags & (O_CREAT | O_TMPFILE)) ? (mode_t)va_arg(ap, int) : 0;
}

int open(const char *path, int flags, ...)
{
    static int (*real)(const char *, int, ...);
    va_list ap;
    mode_t mode;
    if (!real) real = (int (*)(const char *, int, ...))dlsym(RTLD_NEXT, "open");
    va_start(ap, flags);
    mode = mode_arg(flags, ap);
    va_end(ap);
    return real(redirect(path), flags, mode);
}

int open64(const char *path, int flags, ...)
{
    static int (*real)(const char *, int, ...);
    va_list ap;
    mode_t mode;
    if (!real) real = (int (*)(const char *, int, ...))dlsym(RTLD_NEXT, "open64");
    va_start(ap, flags);
    mode = mode_arg(flags, ap);
    va_end(ap);
    return real(redirect(path), flags, mode);
}

int openat(int dirfd, const char *path, int flags, ...)
{
    static int (*real)(int, const char *, int, ...);
    va_list ap;
    mode_t mode;
    if (!real) real = (int (*)(int, const char *, int, ...))dlsym(RTLD_NEXT, "openat");
    va_start(ap, flags);
    mode = mode_arg(flags, ap);
    va_end(ap);
    return real(dirfd, redirect(path), flags, mode);
}

FILE *fopen(const char *path, const char *mode)
{
    static FILE *(*real)(const char *, const char *);
    if (!real) real = (FILE * (*)(const char *, const char *)) dlsym(RTLD_NEXT, "fopen");
    return real(redirect(path), mode);
}

FILE *fopen64(const char *path, const char *mode)
{
    static FILE *(*real)(const char *, const char *);
    if (!real) real = (FILE * (*)(const char *, const char *)) dlsym(RTLD_NEXT, "fopen64");
    return real(redirect(path), mode);
}
