//! A gRPC client that sends raw bytes as a message (what no encoder would), for the tests that
//! play a broken or hostile peer.

use tonic::codegen::http::uri::PathAndQuery;

/// Raw bytes as a gRPC message, for a client that sends what no encoder would.
#[derive(Debug, Clone, Copy, Default)]
pub struct RawCodec;

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use bytes::Buf;
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;
    fn encoder(&mut self) -> RawCodec {
        RawCodec
    }
    fn decoder(&mut self) -> RawCodec {
        RawCodec
    }
}


/// Sends `bytes` as the one message of a `SubmitRollouts` stream to `channel`; returns the
/// answer: `Ok(Some(bytes))` an ack, `Ok(None)` the stream's end with no ack, `Err` a status.
pub async fn submit_raw(channel: tonic::transport::Channel, bytes: Vec<u8>) -> Result<Option<Vec<u8>>, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let path = PathAndQuery::from_static("/awet.v1.Learner/SubmitRollouts");
    let response = grpc.streaming(tonic::Request::new(tokio_stream::iter(vec![bytes])), path, RawCodec).await?;
    response.into_inner().message().await
}
