// A receiving OpenIGTLink client on the reference C++ library (Debian's libopenigtlink-dev), for
// the bridge's tests: it connects to HOST PORT, receives for SECONDS and prints one line per
// message, checking each body's CRC as the library unpacks it.
//   TRANSFORM <device> <stamp_s> r11 r21 r31 r12 r22 r32 r13 r23 r33 tx ty tz
//   POINT <device> <stamp_s> <n> (<name> x y z)...
//   STATUS <device> <stamp_s> <code> <error name> <status string>
//   OTHER <type> <device>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "igtlClientSocket.h"
#include "igtlMessageHeader.h"
#include "igtlOSUtil.h"
#include "igtlPointMessage.h"
#include "igtlStatusMessage.h"
#include "igtlTransformMessage.h"

static double Stamp(igtl::MessageBase* msg) {
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  msg->GetTimeStamp(ts);
  return ts->GetTimeStamp();
}

int main(int argc, char* argv[]) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: %s HOST PORT SECONDS\n", argv[0]);
    return 2;
  }
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(argv[1], std::atoi(argv[2])) != 0) {
    std::fprintf(stderr, "cannot connect to %s:%s\n", argv[1], argv[2]);
    return 1;
  }
  socket->SetReceiveTimeout(200);  // ms, so the deadline below is kept
  igtl::TimeStamp::Pointer clock = igtl::TimeStamp::New();
  clock->GetTime();
  const double deadline = clock->GetTimeStamp() + std::atof(argv[3]);
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  for (;;) {
    clock->GetTime();
    if (clock->GetTimeStamp() > deadline) break;
    header->InitPack();
    char* head = static_cast<char*>(header->GetPackPointer());
    const int size = header->GetPackSize();
    int got = socket->Receive(head, size);
    if (got == 0) break;  // closed by the server
    if (got < 0) continue;  // timed out with nothing read
    // A header split across the timeout: read the rest, or the stream loses its framing.
    while (got < size) {
      int r = socket->Receive(head + got, size - got);
      if (r == 0) break;
      if (r > 0) got += r;
    }
    if (got < size) break;
    header->Unpack();
    const std::string type = header->GetDeviceType();
    if (type == "TRANSFORM") {
      igtl::TransformMessage::Pointer msg = igtl::TransformMessage::New();
      msg->SetMessageHeader(header);
      msg->AllocatePack();
      socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
      if (!(msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) { std::printf("BADCRC TRANSFORM\n"); continue; }
      igtl::Matrix4x4 m;
      msg->GetMatrix(m);
      std::printf("TRANSFORM %s %.6f", msg->GetDeviceName(), Stamp(msg));
      for (int c = 0; c < 4; ++c)
        for (int row = 0; row < 3; ++row) std::printf(" %.6f", m[row][c]);
      std::printf("\n");
    } else if (type == "POINT") {
      igtl::PointMessage::Pointer msg = igtl::PointMessage::New();
      msg->SetMessageHeader(header);
      msg->AllocatePack();
      socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
      if (!(msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) { std::printf("BADCRC POINT\n"); continue; }
      int n = msg->GetNumberOfPointElement();
      std::printf("POINT %s %.6f %d", msg->GetDeviceName(), Stamp(msg), n);
      for (int i = 0; i < n; ++i) {
        igtl::PointElement::Pointer p;
        msg->GetPointElement(i, p);
        igtlFloat32 pos[3];
        p->GetPosition(pos);
        std::printf(" %s %.4f %.4f %.4f", p->GetName(), pos[0], pos[1], pos[2]);
      }
      std::printf("\n");
    } else if (type == "STATUS") {
      igtl::StatusMessage::Pointer msg = igtl::StatusMessage::New();
      msg->SetMessageHeader(header);
      msg->AllocatePack();
      socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
      if (!(msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) { std::printf("BADCRC STATUS\n"); continue; }
      std::printf("STATUS %s %.6f %d %s %s\n", msg->GetDeviceName(), Stamp(msg), msg->GetCode(),
                  msg->GetErrorName(), msg->GetStatusString());
    } else {
      std::printf("OTHER %s %s\n", type.c_str(), header->GetDeviceName());
      socket->Skip(header->GetBodySizeToRead(), 0);
    }
    std::fflush(stdout);
  }
  socket->CloseSocket();
  return 0;
}
