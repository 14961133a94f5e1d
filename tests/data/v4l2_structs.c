/* The bytes tests/test_drivers_v4l2_ioctl.py checks drivers/v4l2_ioctl.py against, laid out by
 * the kernel's own header. Rebuild and rerun on a 64-bit Linux with linux-libc-dev:
 *   gcc -o /tmp/v4l2_structs tests/data/v4l2_structs.c && /tmp/v4l2_structs
 * (recorded on Debian 12, x86-64, linux-libc-dev 6.1). */
#include <stdio.h>
#include <string.h>
#include <stddef.h>
#include <linux/videodev2.h>
static void dump(const char *name, const void *p, size_t n){
  const unsigned char *b=p; printf("%s %zu ", name, n); for(size_t i=0;i<n;i++) printf("%02x", b[i]); printf("\n");}
int main(void){
  printf("QUERYCAP %#lx\nENUM_FMT %#lx\nG_FMT %#lx\nS_FMT %#lx\nREQBUFS %#lx\nQUERYBUF %#lx\nQBUF %#lx\nDQBUF %#lx\nSTREAMON %#lx\nSTREAMOFF %#lx\nG_PARM %#lx\nS_PARM %#lx\nS_CTRL %#lx\n",
   (unsigned long)VIDIOC_QUERYCAP,(unsigned long)VIDIOC_ENUM_FMT,(unsigned long)VIDIOC_G_FMT,(unsigned long)VIDIOC_S_FMT,(unsigned long)VIDIOC_REQBUFS,(unsigned long)VIDIOC_QUERYBUF,(unsigned long)VIDIOC_QBUF,(unsigned long)VIDIOC_DQBUF,(unsigned long)VIDIOC_STREAMON,(unsigned long)VIDIOC_STREAMOFF,(unsigned long)VIDIOC_G_PARM,(unsigned long)VIDIOC_S_PARM,(unsigned long)VIDIOC_S_CTRL);
  printf("offsets buffer: ts %zu seq %zu mem %zu m %zu len %zu req %zu size %zu\n", offsetof(struct v4l2_buffer,timestamp), offsetof(struct v4l2_buffer,sequence), offsetof(struct v4l2_buffer,memory), offsetof(struct v4l2_buffer,m), offsetof(struct v4l2_buffer,length), offsetof(struct v4l2_buffer,request_fd), sizeof(struct v4l2_buffer));
  printf("format: fmt %zu size %zu; streamparm tpf %zu size %zu; reqbufs size %zu\n", offsetof(struct v4l2_format,fmt), sizeof(struct v4l2_format), offsetof(struct v4l2_streamparm, parm.capture.timeperframe), sizeof(struct v4l2_streamparm), sizeof(struct v4l2_requestbuffers));
  printf("flags MONO %#x COPY %#x SOE %#x ERROR %#x mask %#x srcmask %#x\n", V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC, V4L2_BUF_FLAG_TIMESTAMP_COPY, V4L2_BUF_FLAG_TSTAMP_SRC_SOE, V4L2_BUF_FLAG_ERROR, V4L2_BUF_FLAG_TIMESTAMP_MASK, V4L2_BUF_FLAG_TSTAMP_SRC_MASK);
  printf("cid exposure_auto %#x exposure_abs %#x gain %#x\n", V4L2_CID_EXPOSURE_AUTO, V4L2_CID_EXPOSURE_ABSOLUTE, V4L2_CID_GAIN);
  /* a dequeued MJPEG buffer as UVC hands it back: index 2, 48213 bytes, monotonic + start of exposure */
  struct v4l2_buffer b; memset(&b,0,sizeof b);
  b.index=2; b.type=V4L2_BUF_TYPE_VIDEO_CAPTURE; b.bytesused=48213;
  b.flags=V4L2_BUF_FLAG_MAPPED|V4L2_BUF_FLAG_DONE|V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC|V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
  b.field=V4L2_FIELD_NONE; b.timestamp.tv_sec=12345; b.timestamp.tv_usec=678901; b.sequence=4242;
  b.memory=V4L2_MEMORY_MMAP; b.m.offset=0x50000; b.length=614400;
  dump("dqbuf", &b, sizeof b);
  struct v4l2_buffer q; memset(&q,0,sizeof q); q.index=3; q.type=V4L2_BUF_TYPE_VIDEO_CAPTURE; q.memory=V4L2_MEMORY_MMAP;
  dump("qbuf", &q, sizeof q);
  struct v4l2_requestbuffers r; memset(&r,0,sizeof r); r.count=4; r.type=V4L2_BUF_TYPE_VIDEO_CAPTURE; r.memory=V4L2_MEMORY_MMAP;
  dump("reqbufs", &r, sizeof r);
  struct v4l2_format f; memset(&f,0,sizeof f); f.type=V4L2_BUF_TYPE_VIDEO_CAPTURE; f.fmt.pix.width=640; f.fmt.pix.height=480; f.fmt.pix.pixelformat=V4L2_PIX_FMT_MJPEG; f.fmt.pix.field=V4L2_FIELD_NONE;
  dump("s_fmt", &f, sizeof f);
  struct v4l2_streamparm s; memset(&s,0,sizeof s); s.type=V4L2_BUF_TYPE_VIDEO_CAPTURE; s.parm.capture.timeperframe.numerator=1; s.parm.capture.timeperframe.denominator=30;
  dump("s_parm", &s, sizeof s);
  struct v4l2_control c; c.id=V4L2_CID_EXPOSURE_ABSOLUTE; c.value=100; dump("s_ctrl", &c, sizeof c);
  return 0;}
